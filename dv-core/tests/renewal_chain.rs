//! PCWNet's chained renewal (DESIGN §1.5) against values derived here from first principles:
//! the float64 reference schedule, the two-hot of the base written out by hand, and replayed
//! draws. Every cell is made unreliable (the base is 20 px off the filtered answer), so the
//! state after each renewal is the chain value everywhere and the next step's filter shows it:
//! `W = (clamp(x + b(t), −1, 1) + 1) / 2` with `b = 0`.

mod common;
use common::{flat, vectors, Toy};
use dv_core::config::{Config, Preset, Weights};
use dv_core::renewal::{Renewal, Value};
use dv_core::{Grid, Replay, Sampler, TimeBias, VolumeData, VolumeView, Workspace, T};

const L: usize = 48;

/// `linspace(−1, T − 1, S + 1)` truncated to integers, reversed: each step's own `t`.
fn step_times(steps: usize) -> Vec<i64> {
    let mut ts: Vec<i64> = (0..=steps)
        .map(|k| (-1.0 + k as f64 * T as f64 / steps as f64) as i64)
        .collect();
    ts.reverse();
    ts
}

/// The expected filter of every step after the first, from the base disparity and the draws.
fn expected_filters(base: &[f32], grid: Grid, steps: usize, draws: &[Vec<f32>]) -> Vec<Vec<f32>> {
    let ab = flat(&vectors("schedule")["alphas_cumprod"]);
    let (cells, width) = (grid.cells(), grid.width());
    // r₀ = 2·two-hot(d_base) − 1: the 2×2 centre block's mean, in bins, split over two bins.
    let mut r = vec![-1.0f64; L * cells];
    for i in 0..grid.h() {
        for j in 0..grid.w() {
            let at = |a: usize, b: usize| base[(4 * i + 1 + a) * width + 4 * j + 1 + b] as f64;
            let d = (at(0, 0) + at(0, 1) + at(1, 0) + at(1, 1)) / 4.0 / 4.0;
            let (k, frac) = (d.floor() as usize, d - d.floor());
            assert!(k + 1 < L, "the toy keeps the base below the top bin");
            r[k * cells + i * grid.w() + j] = 2.0 * (1.0 - frac) - 1.0;
            r[(k + 1) * cells + i * grid.w() + j] = 2.0 * frac - 1.0;
        }
    }
    // Draw order: the Gaussian start, then per step with a next step: DDIM noise, renewal draw.
    assert_eq!(draws.len(), 1 + 2 * (steps - 1));
    let times = step_times(steps);
    (0..steps - 1)
        .map(|s| {
            let a = ab[times[s] as usize];
            let eps = &draws[2 + 2 * s];
            // x-space chain: renoised as it is, never mapped through 2r − 1 again.
            for (rv, &e) in r.iter_mut().zip(eps) {
                *rv = a.sqrt() * *rv + (1.0 - a).sqrt() * e as f64;
            }
            r.iter().map(|&x| ((x.clamp(-1.0, 1.0) + 1.0) / 2.0) as f32).collect()
        })
        .collect()
}

/// Runs `config` on a toy whose base is 5 bins off; returns the base and each step's filter.
fn run(config: &Config, draws: &[Vec<f32>], grid: Grid) -> (Vec<f32>, Vec<Vec<f32>>) {
    let cells = grid.cells();
    let target: Vec<f32> = (0..cells).map(|i| 6.0 + 0.7 * i as f32).collect();
    let mut toy = Toy::new(target);
    toy.kappa = 2.0;
    toy.base_offset = 5.0;
    let volume = vec![0.0f32; L * cells];
    let view = VolumeView::new(VolumeData::F32(&volume), 1, L, grid.h(), grid.w()).unwrap();
    let bias = vec![[0.0f32; L]; T];
    let sampler = Sampler::<L>::new(config.clone(), TimeBias::new(&bias).unwrap()).unwrap();
    let mut slab = vec![0.0; Workspace::<L>::len(grid, config)];
    let mut ws = Workspace::<L>::new(grid, config, &mut slab).unwrap();
    let recorded: Vec<f32> = draws.concat();
    let mut replay = Replay::new(&recorded);
    let mut filters = Vec::new();
    sampler
        .run_observed(&view, &mut toy, &mut replay, &mut ws, |r| {
            assert!(r.reliable.iter().all(|&v| v == 0.0), "every cell must stay unreliable");
            filters.push(r.filter.to_vec());
        })
        .unwrap();
    assert_eq!(replay.remaining(), 0, "exactly the documented draws were consumed");
    (ws.base_disparity().expect("the base is kept").to_vec(), filters)
}

/// Distinct, reproducible draws per tensor, within ±1.5 so few bins clamp.
fn draws(count: usize, len: usize) -> Vec<Vec<f32>> {
    (0..count)
        .map(|k| {
            (0..len)
                .map(|i| (((i * 7919 + k * 104_729) % 1000) as f32 / 1000.0 - 0.5) * 3.0)
                .collect()
        })
        .collect()
}

fn check(name: &str, config: &Config) {
    let grid = Grid::new(3, 4).unwrap();
    let steps = config.steps;
    let d = draws(1 + 2 * (steps - 1), L * grid.cells());
    let (base, filters) = run(config, &d, grid);
    let expected = expected_filters(&base, grid, steps, &d);
    assert_eq!(filters.len(), steps);
    let mut unclamped = 0;
    for (s, (got, want)) in filters[1..].iter().zip(&expected).enumerate() {
        for (i, (&g, &w)) in got.iter().zip(want).enumerate() {
            assert!(
                (g - w).abs() < 2e-6,
                "{name}: step {} element {i}: W {g}, expected {w}",
                s + 2
            );
            unclamped += (w > 0.0 && w < 1.0) as usize;
        }
    }
    let total = (steps - 1) * L * grid.cells();
    assert!(
        unclamped * 2 > total,
        "{name}: most bins must be informative ({unclamped}/{total})"
    );
}

#[test]
fn pcwnet_preset_chains_in_x_space() {
    let config = Preset::PcwnetKitti12.config();
    assert_eq!(config.renewal.map(|r| r.value), Some(Value::QSampleChain));
    check("pcwnet-kitti12", &config);
}

#[test]
fn four_step_chain_renews_three_times_in_x_space() {
    let config = Config {
        steps: 4,
        renewal: Some(Renewal {
            tau_base: 1.0,
            tau_unc: 1.0,
            value: Value::QSampleChain,
        }),
        weights: Weights::from_slice(&[0.7, 0.0, 0.0, 0.1, 0.2]).unwrap(),
        ..Preset::PcwnetKitti12.config()
    };
    check("4-step chain", &config);
}
