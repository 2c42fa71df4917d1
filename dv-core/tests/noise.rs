//! The seeded noise: Box–Muller against the f64 transform of the same uniforms, moments,
//! and draw order (odd lengths, batches).

use dv_core::{NoiseSource, Pcg32};

/// The f64 Box–Muller of the uniforms `Pcg32` draws (same 24-bit uniforms, same order).
fn reference(seed: u64, n: usize) -> Vec<f64> {
    let mut g = Pcg32::new(seed);
    let mut out = Vec::with_capacity(n + 1);
    while out.len() < n {
        let u1 = 1.0 - g.uniform() as f64;
        let u2 = g.uniform() as f64;
        let r = (-2.0 * u1.ln()).sqrt();
        let a = std::f64::consts::TAU * u2;
        out.extend([r * a.cos(), r * a.sin()]);
    }
    out.truncate(n);
    out
}

#[test]
fn gaussians_match_the_f64_transform() {
    let n = 1_000_001; // odd: the last value is the first of a pair
    let mut got = vec![0.0f32; n];
    Pcg32::new(42).fill_gaussian(&mut got).unwrap();
    let want = reference(42, n);
    let worst = got
        .iter()
        .zip(&want)
        .map(|(&g, &w)| (g as f64 - w).abs() / w.abs().max(1.0))
        .fold(0.0f64, f64::max);
    assert!(worst < 5e-7, "worst error {worst:e}");
    // The extremes are there too: the smallest u₁ = 2⁻²⁴ gives |z| up to 5.77.
    let max = got.iter().fold(0.0f32, |m, v| m.max(v.abs()));
    assert!(max > 4.0 && max < 5.8, "largest |z| {max}");
}

#[test]
fn moments_are_standard_normal() {
    let mut z = vec![0.0f32; 1 << 20];
    Pcg32::new(7).fill_gaussian(&mut z).unwrap();
    let n = z.len() as f64;
    let mean = z.iter().map(|&v| v as f64).sum::<f64>() / n;
    let var = z.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / n;
    let kurt = z.iter().map(|&v| (v as f64 - mean).powi(4)).sum::<f64>() / n / (var * var);
    // Standard errors at 2²⁰ samples: mean 1e-3, variance 1.4e-3, kurtosis 5e-3.
    assert!(mean.abs() < 5e-3, "mean {mean}");
    assert!((var - 1.0).abs() < 7e-3, "variance {var}");
    assert!((kurt - 3.0).abs() < 0.03, "kurtosis {kurt}");
}

#[test]
fn draw_order_does_not_depend_on_how_the_buffer_is_split() {
    // One fill of 1001 values vs the pair-at-a-time definition, and vs fills of 256 + 745.
    let mut whole = vec![0.0f32; 1001];
    Pcg32::new(3).fill_gaussian(&mut whole).unwrap();
    let mut g = Pcg32::new(3);
    let pairs: Vec<f32> = (0..501).flat_map(|_| <[f32; 2]>::from(g.gaussian_pair())).collect();
    assert!(whole.iter().zip(&pairs).all(|(a, b)| a.to_bits() == b.to_bits()));
    let mut g = Pcg32::new(3);
    let (mut a, mut b) = (vec![0.0f32; 256], vec![0.0f32; 745]);
    g.fill_gaussian(&mut a).unwrap();
    g.fill_gaussian(&mut b).unwrap();
    let split: Vec<f32> = a.into_iter().chain(b).collect();
    assert!(whole.iter().zip(&split).all(|(x, y)| x.to_bits() == y.to_bits()));
    // Another seed, another stream.
    let mut other = vec![0.0f32; 1001];
    Pcg32::new(4).fill_gaussian(&mut other).unwrap();
    assert!(whole != other);
}

#[test]
fn uniforms_are_in_range_and_flat() {
    let mut u = vec![0.0f32; 1 << 20];
    Pcg32::new(9).fill_uniform(&mut u).unwrap();
    assert!(u.iter().all(|&v| (0.0..1.0).contains(&v)));
    let mut bins = [0usize; 16];
    for &v in &u {
        bins[(v * 16.0) as usize] += 1;
    }
    let expect = u.len() / 16; // 65 536 ± 256 (1 σ)
    assert!(bins.iter().all(|&b| b.abs_diff(expect) < 1500), "{bins:?}");
}

#[test]
fn four_lane_stream_is_the_serial_stream() {
    for n in [0usize, 1, 3, 4, 5, 255, 1000] {
        let (mut a, mut b) = (Pcg32::new(11), Pcg32::new(11));
        let mut fast = vec![0u32; n];
        a.fill_u32(&mut fast);
        let serial: Vec<u32> = (0..n).map(|_| b.next_u32()).collect();
        assert_eq!(fast, serial, "n = {n}");
        assert_eq!(a.next_u32(), b.next_u32(), "state after {n}");
    }
    // Uniform fills agree with one `uniform()` per value.
    let (mut a, mut b) = (Pcg32::new(5), Pcg32::new(5));
    let mut u = vec![0.0f32; 777];
    a.fill_uniform(&mut u).unwrap();
    assert!(u.iter().all(|&v| v.to_bits() == b.uniform().to_bits()));
}

#[test]
fn advance_skips_exactly_as_many_draws() {
    for &(seed, delta) in &[(0u64, 0u64), (1, 1), (7, 2), (42, 255), (9, 1000), (3, 65_537)] {
        let mut stepped = Pcg32::new(seed);
        for _ in 0..delta {
            stepped.next_u32();
        }
        let mut jumped = Pcg32::new(seed);
        jumped.advance(delta);
        let next: Vec<u32> = (0..8).map(|_| stepped.next_u32()).collect();
        let got: Vec<u32> = (0..8).map(|_| jumped.next_u32()).collect();
        assert_eq!(got, next, "seed {seed}, delta {delta}");
    }
    // A full period (2⁶⁴ draws) comes back to the same state.
    let mut g = Pcg32::new(5);
    let first = g.clone().next_u32();
    g.advance(u64::MAX);
    g.next_u32();
    assert_eq!(g.next_u32(), first);
}

#[test]
fn a_gaussian_fill_split_at_even_offsets_gives_the_same_values() {
    // As `dv-tract` splits a fill into bands: each band's generator advanced to its first draw.
    let n = 10_001;
    let mut whole = vec![0.0f32; n];
    let mut g = Pcg32::new(11);
    g.fill_gaussian(&mut whole).unwrap();
    let mut banded = vec![0.0f32; n];
    for start in (0..n).step_by(2_500) {
        let mut b = Pcg32::new(11);
        b.advance(start as u64);
        let end = (start + 2_500).min(n);
        b.fill_gaussian(&mut banded[start..end]).unwrap();
    }
    assert_eq!(banded, whole);
    let mut after = Pcg32::new(11);
    after.advance(Pcg32::gaussian_draws(n));
    assert_eq!(after.next_u32(), g.next_u32(), "the whole fill's draws");
}
