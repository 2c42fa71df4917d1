//! The fused regression against a naive reference written here: materialised trilinear
//! upsampling (PyTorch `align_corners=False`, source coordinates below 0 clamped to 0, the
//! upper tap clamped to the edge), softmax over disparity, expectation — all in f64.
//! Tolerance: 1e-4 px on disparity and uncertainty (DESIGN §3).

use dv_core::{regress, Grid, Map, Pixels};
use proptest::prelude::*;

const L: usize = 48;
const D: usize = 4 * L;

/// PyTorch's linear source index for an output index.
fn src(i: usize, n_in: usize, n_out: usize) -> (usize, usize, f64) {
    let s = ((i as f64 + 0.5) * (n_in as f64 / n_out as f64) - 0.5).max(0.0);
    let i0 = (s.floor() as usize).min(n_in - 1);
    let i1 = if i0 < n_in - 1 { i0 + 1 } else { i0 };
    (i0, i1, s - i0 as f64)
}

fn naive(cost: &[f32], h: usize, w: usize) -> (Vec<f64>, Vec<f64>) {
    let (hh, ww) = (4 * h, 4 * w);
    let at = |l: usize, y: usize, x: usize| cost[(l * h + y) * w + x] as f64;
    let mut up = vec![0.0f64; D * hh * ww];
    for dd in 0..D {
        let (l0, l1, fl) = src(dd, L, D);
        for y in 0..hh {
            let (y0, y1, fy) = src(y, h, hh);
            for x in 0..ww {
                let (x0, x1, fx) = src(x, w, ww);
                let plane = |l| {
                    let r0 = (1.0 - fx) * at(l, y0, x0) + fx * at(l, y0, x1);
                    let r1 = (1.0 - fx) * at(l, y1, x0) + fx * at(l, y1, x1);
                    (1.0 - fy) * r0 + fy * r1
                };
                up[(dd * hh + y) * ww + x] = (1.0 - fl) * plane(l0) + fl * plane(l1);
            }
        }
    }
    let (mut disp, mut unc) = (vec![0.0; hh * ww], vec![0.0; hh * ww]);
    for p in 0..hh * ww {
        let z: Vec<f64> = (0..D).map(|dd| up[dd * hh * ww + p]).collect();
        let m = z.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
        let e: Vec<f64> = z.iter().map(|v| (v - m).exp()).collect();
        let s: f64 = e.iter().sum();
        let d: f64 = e.iter().enumerate().map(|(k, v)| k as f64 * v).sum::<f64>() / s;
        let u: f64 = e.iter().enumerate().map(|(k, v)| (k as f64 - d).abs() * v).sum::<f64>() / s;
        disp[p] = d;
        unc[p] = u;
    }
    (disp, unc)
}

/// An `h × w` grid's cost (`L` levels) uniform in `±scale`, drawn from `rng`.
fn uniform_cost(rng: &mut dv_core::Pcg32, h: usize, w: usize, scale: f32) -> Vec<f32> {
    (0..L * h * w).map(|_| scale * (2.0 * rng.uniform() - 1.0)).collect()
}

/// Two near-equal modes at levels `a` and `b` (`gap` apart) on a uniform `±scale` floor.
fn bimodal_cost(
    rng: &mut dv_core::Pcg32,
    (h, w): (usize, usize),
    (a, b): (usize, usize),
    gap: f32,
    scale: f32,
) -> Vec<f32> {
    let mut cost = uniform_cost(rng, h, w, scale);
    for c in 0..h * w {
        cost[a * h * w + c] = scale + 1.0;
        cost[b * h * w + c] = scale + 1.0 + gap;
    }
    cost
}

/// The fused regression's disparity and uncertainty, and the naive reference's.
#[allow(clippy::type_complexity)]
fn both(cost: &[f32], h: usize, w: usize) -> ((Vec<f32>, Vec<f32>), (Vec<f64>, Vec<f64>)) {
    let grid = Grid::new(h, w).unwrap();
    let (mut d, mut u) = (vec![0.0; grid.pixels()], vec![0.0; grid.pixels()]);
    regress::regress::<L>(cost, grid, &mut d, &mut u).unwrap();
    ((d, u), naive(cost, h, w))
}

fn check(cost: &[f32], h: usize, w: usize) -> Result<(), TestCaseError> {
    let ((d, u), (nd, nu)) = both(cost, h, w);
    for p in 0..d.len() {
        prop_assert!(d[p].is_finite() && u[p].is_finite(), "non-finite at {p}");
        prop_assert!((d[p] as f64 - nd[p]).abs() < 1e-4, "d[{p}] {} vs {}", d[p], nd[p]);
        prop_assert!((u[p] as f64 - nu[p]).abs() < 1e-4, "u[{p}] {} vs {}", u[p], nu[p]);
    }
    Ok(())
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(48))]
    #[test]
    fn matches_naive_on_random_costs(
        h in 1usize..4, w in 1usize..4,
        scale in prop::sample::select(vec![0.1f32, 1.0, 8.0, 60.0]),
        seed in any::<u64>(),
    ) {
        let cost = uniform_cost(&mut dv_core::Pcg32::new(seed), h, w, scale);
        check(&cost, h, w)?;
    }

    /// Two near-equal modes far apart on a random background: the disparity moves ~30 px per
    /// unit of logit difference between the modes, the hardest case for the rounding of the
    /// per-level exponentials (the modes' weights are products with their neighbours').
    #[test]
    fn matches_naive_on_bimodal_costs(
        a in 0usize..12, b in 30usize..L, gap in -0.3f32..0.3,
        scale in prop::sample::select(vec![1.0f32, 30.0, 120.0, 250.0]),
        seed in any::<u64>(),
    ) {
        let cost = bimodal_cost(&mut dv_core::Pcg32::new(seed), (2, 3), (a, b), gap, scale);
        check(&cost, 2, 3)?;
    }

    /// Sharp single peaks (the trained network's usual output) at random bins.
    #[test]
    fn matches_naive_on_peaked_costs(peak in 0usize..L, height in 1.0f32..400.0) {
        let cost: Vec<f32> = (0..L * 2 * 2).map(|i| if i / 4 == peak { height } else { 0.0 }).collect();
        check(&cost, 2, 2)?;
    }
}

/// Single peaks of 150–1000 logits over a sloping floor (so the two sides of a peak weigh
/// differently): past ~184 logits the fast form's largest term underflows and the exact
/// per-term form takes over; both sides must match.
#[test]
fn steep_peaks_on_both_sides_of_the_exact_fallback() {
    let (h, w) = (2, 2);
    for height in [150.0f32, 176.0, 184.0, 192.0, 260.0, 700.0, 1000.0] {
        for peak in [0, 1, 23, 46, 47] {
            let level = |i: usize| i / (h * w);
            let cost: Vec<f32> = (0..L * h * w)
                .map(|i| {
                    if level(i) == peak {
                        height
                    } else {
                        -0.5 * level(i) as f32
                    }
                })
                .collect();
            check(&cost, h, w).unwrap_or_else(|e| panic!("height {height}, peak {peak}: {e}"));
        }
    }
}

#[test]
fn extreme_logits_stay_finite_and_exact() {
    let (h, w) = (2, 3);
    for scale in [1e3f32, 1e4, 1e30, 3e38] {
        let cost = uniform_cost(&mut dv_core::Pcg32::new(scale.to_bits() as u64), h, w, scale);
        check(&cost, h, w).unwrap_or_else(|e| panic!("scale {scale}: {e}"));
    }
    // One huge logit among very negative ones, and the all-equal cost (uniform: d = 95.5).
    let mut cost = vec![-3e38f32; L * h * w];
    cost[17 * h * w] = 3e38;
    check(&cost, h, w).unwrap();
    let flat = vec![5.0f32; L * h * w];
    check(&flat, h, w).unwrap();
    let grid = Grid::new(h, w).unwrap();
    let (mut d, mut u) = (vec![0.0; grid.pixels()], vec![0.0; grid.pixels()]);
    regress::regress::<L>(&flat, grid, &mut d, &mut u).unwrap();
    assert!(d.iter().all(|&v| (v - 95.5).abs() < 1e-4));
}

/// An `h × w` grid, a cost uniform in `±scale` from `seed`, and its full regression.
fn random_frame(h: usize, w: usize, seed: u64, scale: f32) -> (Grid, Vec<f32>, Vec<f32>, Vec<f32>) {
    let grid = Grid::new(h, w).unwrap();
    let cost = uniform_cost(&mut dv_core::Pcg32::new(seed), h, w, scale);
    let (mut d, mut u) = (vec![0.0; grid.pixels()], vec![0.0; grid.pixels()]);
    regress::regress::<L>(&cost, grid, &mut d, &mut u).unwrap();
    (grid, cost, d, u)
}

/// Row bands (how `dv-tract` splits the regression across threads) give the whole frame's
/// result bit for bit, and bands outside the image are refused.
#[test]
fn row_bands_are_bit_identical() {
    let (grid, cost, d, u) = random_frame(5, 3, 7, 6.0);
    let width = grid.width();
    let (mut bd, mut bu) = (vec![0.0; grid.pixels()], vec![0.0; grid.pixels()]);
    for rows in [0..7, 7..8, 8..20] {
        let span = rows.start * width..rows.end * width;
        regress::regress_rows::<L>(
            &cost,
            grid,
            Pixels::All,
            rows,
            &mut bd[span.clone()],
            Some(&mut bu[span]),
        )
        .unwrap();
    }
    assert!(d.iter().zip(&bd).all(|(a, b)| a.to_bits() == b.to_bits()));
    assert!(u.iter().zip(&bu).all(|(a, b)| a.to_bits() == b.to_bits()));
    let mut one = vec![0.0; width];
    let mut two = vec![0.0; width];
    assert!(regress::regress_rows::<L>(&cost, grid, Pixels::All, 20..21, &mut one, Some(&mut two)).is_err());
    assert!(regress::regress_rows::<L>(&cost, grid, Pixels::All, 0..2, &mut one, Some(&mut two)).is_err());
    assert!(regress::regress_rows::<L>(&cost, grid, Pixels::Centres, 10..11, &mut one, Some(&mut two)).is_err());
}

/// The centre layout (what the sampler computes for steps nothing integrates) holds exactly
/// the full map's pixels at rows and columns `4i+1, 4i+2`, bit for bit, whole or in bands.
#[test]
fn centres_are_the_full_maps_pixels() {
    let (grid, cost, d, u) = random_frame(4, 5, 11, 8.0);
    let (h, w) = (grid.h(), grid.w());
    let c = Pixels::Centres;
    let (rows, cols) = (c.rows(grid), c.cols(grid));
    assert_eq!((rows, cols), (2 * h, 2 * w));
    let (mut cd, mut cu) = (vec![0.0; c.len(grid)], vec![0.0; c.len(grid)]);
    for band in [0..3, 3..8] {
        let span = band.start * cols..band.end * cols;
        regress::regress_rows::<L>(&cost, grid, c, band, &mut cd[span.clone()], Some(&mut cu[span])).unwrap();
    }
    // Without uncertainty: the same disparities.
    let mut cd2 = vec![0.0; c.len(grid)];
    regress::regress_rows::<L>(&cost, grid, c, 0..rows, &mut cd2, None).unwrap();
    assert!(cd.iter().zip(&cd2).all(|(a, b)| a.to_bits() == b.to_bits()));
    let full = Map::all("d", &d, grid).unwrap();
    let centres = Map::new("d", &cd, c, grid).unwrap();
    for (y, x) in (0..rows).flat_map(|y| (0..cols).map(move |x| (y, x))) {
        let p = c.full(y) * grid.width() + c.full(x);
        assert_eq!(cd[y * cols + x].to_bits(), d[p].to_bits(), "disparity at {y},{x}");
        assert_eq!(cu[y * cols + x].to_bits(), u[p].to_bits(), "uncertainty at {y},{x}");
        let (i, j, a, b) = (y / 2, x / 2, y % 2, x % 2);
        assert_eq!(full.centre(i, j, a, b).to_bits(), centres.centre(i, j, a, b).to_bits());
        assert_eq!(c.full(y), 4 * i + 1 + a);
    }
}

/// The worst error over a fixed family of the hard cases above (random floors of every scale,
/// bimodal costs with the modes at every distance, sharp peaks), printed with `--nocapture` so
/// a change to the regression shows its margin, not only pass or fail. Each family must stay
/// within half the contract's 1e-4 px.
#[test]
fn worst_error_has_margin() {
    let (h, w) = (2, 3);
    let mut worst = [0.0f64; 4]; // random d, random u, bimodal d, bimodal u
    let mut measure = |cost: &[f32], slot: usize| {
        let ((d, u), (nd, nu)) = both(cost, h, w);
        for p in 0..d.len() {
            worst[slot] = worst[slot].max((d[p] as f64 - nd[p]).abs());
            worst[slot + 1] = worst[slot + 1].max((u[p] as f64 - nu[p]).abs());
        }
    };
    for seed in 0..64u64 {
        let mut rng = dv_core::Pcg32::new(seed);
        let scale = [0.1f32, 1.0, 8.0, 60.0][seed as usize % 4];
        measure(&uniform_cost(&mut rng, h, w, scale), 0);
        let (a, b) = (seed as usize % 12, 30 + seed as usize % 18);
        let scale = [1.0f32, 30.0, 120.0, 250.0][(seed / 4) as usize % 4];
        let gap = 0.3 * (2.0 * rng.uniform() - 1.0);
        measure(&bimodal_cost(&mut rng, (h, w), (a, b), gap, scale), 2);
    }
    println!(
        "worst |error| px: random d {:.2e} u {:.2e}; bimodal d {:.2e} u {:.2e}",
        worst[0], worst[1], worst[2], worst[3]
    );
    assert!(worst.iter().all(|&e| e < 5e-5), "{worst:?}");
}
