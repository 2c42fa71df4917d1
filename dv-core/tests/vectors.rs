//! dv-core against the float64 reference vectors of `tests/vectors/` (copied from the
//! project's shared vectors). Tolerances: f64 paths 1e-12 relative; f32 paths a few ulps.

mod common;
use common::{flat, rel, vectors};
use dv_core::{filter, regress, schedule, twohot, Grid, Map, Schedule};

#[test]
fn schedule_matches_vectors() {
    let v = vectors("schedule");
    let s = Schedule::cosine();
    let ab = flat(&v["alphas_cumprod"]);
    let betas = flat(&v["betas"]);
    assert_eq!(ab.len(), schedule::T);
    for t in 0..schedule::T {
        assert!(
            rel(s.alpha_bar(t), ab[t]) < 1e-12,
            "alpha_bar[{t}] {} vs {}",
            s.alpha_bar(t),
            ab[t]
        );
        assert!(rel(s.beta(t), betas[t]) < 1e-12, "beta[{t}]");
    }
    // The check values quoted in DESIGN §1.1.
    assert!(rel(s.alpha_bar(999), 2.4287669070348542e-9) < 1e-12);
    assert!(rel(s.beta(0), 4.128422482196914e-5) < 1e-12);
}

#[test]
fn ddim_matches_vectors() {
    let v = vectors("ddim");
    let s = Schedule::cosine();
    let steps = v["steps"].as_object().expect("steps");
    assert!(steps.len() >= 6);
    for (n, list) in steps {
        let n: usize = n.parse().expect("step count");
        let got = s.ddim(n, 1.0).expect("ddim");
        let want = list.as_array().expect("list");
        assert_eq!(got.len(), want.len());
        for (g, w) in got.iter().zip(want) {
            assert_eq!(g.t as i64, w["t"].as_i64().expect("t"));
            assert_eq!(g.t_next as i64, w["t_next"].as_i64().expect("t_next"));
            match g.update {
                None => assert!(w["sigma"].is_null()),
                Some(u) => {
                    assert!(rel(u.sqrt_ab_next, w["sqrt_ab_next"].as_f64().expect("f")) < 1e-12);
                    assert!(rel(u.sigma, w["sigma"].as_f64().expect("f")) < 1e-12);
                    assert!(
                        rel(u.c, w["c"].as_f64().expect("f")) < 1e-10,
                        "c for S={n}: {} vs {}",
                        u.c,
                        w["c"]
                    );
                }
            }
        }
    }
}

#[test]
fn ddim_pairs_as_design_lists() {
    let p = |s| schedule::pairs(s).expect("pairs").to_vec();
    assert_eq!(p(5), vec![(999, 799), (799, 599), (599, 399), (399, 199), (199, -1)]);
    assert_eq!(p(3), vec![(999, 665), (665, 332), (332, -1)]);
    assert_eq!(p(2), vec![(999, 499), (499, -1)]);
    assert_eq!(p(1), vec![(999, -1)]);
}

#[test]
fn twohot_matches_vectors() {
    let v = vectors("twohot");
    for case in v["cases"].as_array().expect("cases") {
        let disp: Vec<f32> = flat(&case["disparity_full"]).iter().map(|&x| x as f32).collect();
        let want = flat(&case["twohot"]);
        let rows = case["disparity_full"].as_array().expect("rows").len();
        let grid = Grid::from_image(rows, disp.len() / rows).expect("grid");
        let maxdisp = case["maxdisp"].as_u64().expect("maxdisp") as usize;
        let levels = maxdisp / 4;
        let mut reduced = vec![0.0; grid.cells()];
        twohot::reduce(Map::all("d", &disp, grid).expect("map"), grid, maxdisp, &mut reduced).expect("reduce");
        let mut got = vec![0.0; levels * grid.cells()];
        twohot::encode(&reduced, levels, false, &mut got).expect("encode");
        assert_eq!(got.len(), want.len());
        for (i, (&g, &w)) in got.iter().zip(&want).enumerate() {
            // f32 path: the reduced disparity (< 48 bins) carries ~4e-6 of rounding.
            assert!((g as f64 - w).abs() < 1e-5, "twohot[{i}] {g} vs {w}");
        }
    }
}

#[test]
fn filter_matches_vectors() {
    let v = vectors("filter");
    let x: Vec<f32> = flat(&v["x"]).iter().map(|&x| x as f32).collect();
    let bias: Vec<f32> = flat(&v["bias"]).iter().map(|&x| x as f32).collect();
    let want = flat(&v["W"]);
    let bias: [f32; 48] = bias.try_into().expect("48 biases");
    let mut got = vec![0.0; x.len()];
    filter::compute::<48>(&x, &bias, &mut got).expect("filter");
    for (i, (&g, &w)) in got.iter().zip(&want).enumerate() {
        assert!((g as f64 - w).abs() < 2e-7, "W[{i}] {g} vs {w}");
    }
}

#[test]
fn regress_matches_vectors() {
    let v = vectors("regress");
    for (n, case) in v["cases"].as_array().expect("cases").iter().enumerate() {
        let cost: Vec<f32> = flat(&case["cost"]).iter().map(|&x| x as f32).collect();
        let rows = case["disparity"].as_array().expect("rows").len();
        let want_d = flat(&case["disparity"]);
        let want_u = flat(&case["uncertainty"]);
        let grid = Grid::from_image(rows, want_d.len() / rows).expect("grid");
        let mut d = vec![0.0; grid.pixels()];
        let mut u = vec![0.0; grid.pixels()];
        regress::regress::<48>(&cost, grid, &mut d, &mut u).expect("regress");
        for i in 0..d.len() {
            assert!(
                (d[i] as f64 - want_d[i]).abs() < 1e-4,
                "case {n} d[{i}] {} vs {}",
                d[i],
                want_d[i]
            );
            assert!(
                (u[i] as f64 - want_u[i]).abs() < 1e-4,
                "case {n} u[{i}] {} vs {}",
                u[i],
                want_u[i]
            );
        }
    }
}
