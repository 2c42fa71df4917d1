//! Property tests of the two-hot invariants (DESIGN §1.2).

use dv_core::{twohot, Grid, Map, Pixels};
use proptest::prelude::*;

const L: usize = 48;

fn moments(p: &[f32]) -> (f64, f64) {
    let sum: f64 = p.iter().map(|&v| v as f64).sum();
    let mean: f64 = p.iter().enumerate().map(|(k, &v)| k as f64 * v as f64).sum();
    (sum, mean)
}

proptest! {
    #[test]
    fn weights_sum_to_one_and_mean_is_the_disparity(d in 0.0f32..(L as f32 - 1.0)) {
        let mut p = vec![0.0; L];
        twohot::encode(&[d], L, false, &mut p).unwrap();
        let (sum, mean) = moments(&p);
        prop_assert!((sum - 1.0).abs() < 1e-6, "sum {sum}");
        prop_assert!((mean - d as f64).abs() < 1e-4, "mean {mean} vs {d}");
        prop_assert!(p.iter().filter(|&&v| v != 0.0).count() <= 2);
    }

    #[test]
    fn saturates_at_the_top_bin(d in (L as f32 - 1.0)..1000.0f32) {
        let mut p = vec![0.0; L];
        twohot::encode(&[d], L, false, &mut p).unwrap();
        prop_assert_eq!(p[L - 1], 1.0);
        let (sum, mean) = moments(&p);
        prop_assert_eq!(sum, 1.0);
        prop_assert_eq!(mean, (L - 1) as f64);
    }

    #[test]
    fn signed_form_is_two_p_minus_one(d in -10.0f32..300.0) {
        let (mut p, mut x) = (vec![0.0; L], vec![0.0; L]);
        twohot::encode(&[d], L, false, &mut p).unwrap();
        twohot::encode(&[d], L, true, &mut x).unwrap();
        for (a, b) in p.iter().zip(&x) {
            prop_assert!((2.0 * a - 1.0 - b).abs() < 1e-6);
        }
    }

    /// The full path: a full-resolution map is clamped, reduced over each cell's 2×2 centre
    /// block and divided by 4; the two-hot mean then equals that reduced value.
    #[test]
    fn full_resolution_path(vals in prop::collection::vec(-20.0f32..260.0, 8 * 12)) {
        let grid = Grid::from_image(8, 12).unwrap();
        let mut reduced = vec![0.0; grid.cells()];
        twohot::reduce(Map::all("d", &vals, grid).unwrap(), grid, 4 * L, &mut reduced).unwrap();
        // The centre layout holds just the pixels the reduction reads: same bits.
        let c = Pixels::Centres;
        let centres: Vec<f32> = (0..c.rows(grid))
            .flat_map(|y| (0..c.cols(grid)).map(move |x| (y, x)))
            .map(|(y, x)| vals[c.full(y) * 12 + c.full(x)])
            .collect();
        let mut from_centres = vec![0.0; grid.cells()];
        twohot::reduce(Map::new("d", &centres, c, grid).unwrap(), grid, 4 * L, &mut from_centres).unwrap();
        prop_assert!(reduced.iter().zip(&from_centres).all(|(a, b)| a.to_bits() == b.to_bits()));
        let mut p = vec![0.0; L * grid.cells()];
        twohot::encode(&reduced, L, false, &mut p).unwrap();
        for cell in 0..grid.cells() {
            let (i, j) = (cell / grid.w(), cell % grid.w());
            let at = |y: usize, x: usize| vals[y * 12 + x].clamp(0.0, 191.0) as f64;
            let want = (at(4 * i + 1, 4 * j + 1) + at(4 * i + 1, 4 * j + 2) + at(4 * i + 2, 4 * j + 1) + at(4 * i + 2, 4 * j + 2)) / 16.0;
            prop_assert!((reduced[cell] as f64 - want).abs() < 1e-4);
            let column: Vec<f32> = (0..L).map(|l| p[l * grid.cells() + cell]).collect();
            let (sum, mean) = moments(&column);
            prop_assert!((sum - 1.0).abs() < 1e-6);
            prop_assert!((mean - want.min((L - 1) as f64)).abs() < 1e-4);
        }
    }
}
