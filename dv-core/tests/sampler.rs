//! The reverse process with a toy aggregator (DESIGN §1.4): convergence, renewal, integration,
//! determinism and replay.

mod common;
use common::Toy;
use dv_core::config::{Config, Preset, Start};
use dv_core::renewal::{Renewal, Value};
use dv_core::{Grid, Pcg32, Pixels, Replay, SampleError, Sampler, TimeBias, VolumeData, VolumeView, Workspace, T};

const L: usize = 48;

struct Frame {
    grid: Grid,
    volume: Vec<f32>,
    bias: Vec<[f32; L]>,
}

impl Frame {
    fn new(h: usize, w: usize) -> Self {
        let grid = Grid::new(h, w).unwrap();
        Frame {
            grid,
            volume: vec![0.0; L * grid.cells()],
            bias: vec![[0.0; L]; T],
        }
    }
    fn view(&self) -> VolumeView<'_> {
        VolumeView::new(VolumeData::F32(&self.volume), 1, L, self.grid.h(), self.grid.w()).unwrap()
    }
    /// A smooth target bin field (a slanted plane, 5 to ~20 bins): interpolating between
    /// cells keeps a blended quadratic cost peaked on the plane.
    fn field(&self) -> Vec<f32> {
        let w = self.grid.w();
        (0..self.grid.cells())
            .map(|i| 5.0 + 1.25 * (i / w) as f32 + 0.75 * (i % w) as f32)
            .collect()
    }
}

/// Runs `config`; returns (output, per-step disparities, base).
fn run(frame: &Frame, toy: &mut Toy, config: &Config, seed: u64) -> (Vec<f32>, Vec<Vec<f32>>, Vec<f32>) {
    let sampler = Sampler::<L>::new(config.clone(), TimeBias::new(&frame.bias).unwrap()).unwrap();
    let mut slab = vec![0.0; Workspace::<L>::len(frame.grid, config)];
    let mut ws = Workspace::<L>::new(frame.grid, config, &mut slab).unwrap();
    let mut steps = Vec::new();
    sampler
        .run_observed(&frame.view(), toy, &mut Pcg32::new(seed), &mut ws, |r| {
            steps.push(r.disparity.to_vec())
        })
        .unwrap();
    let base = ws.base_disparity().map(<[f32]>::to_vec).unwrap_or_default();
    (ws.disparity().to_vec(), steps, base)
}

/// Disparity (px) a cost peaked at bin `b` regresses to: bin k sits at 4k + 1.5.
fn px(b: f32) -> f32 {
    4.0 * b + 1.5
}

#[test]
fn converges_to_the_toy_field() {
    let frame = Frame::new(6, 8);
    let target = frame.field();
    for preset in Preset::ALL {
        let mut toy = Toy::new(target.clone());
        toy.kappa = 4.0;
        toy.gain = 0.5;
        let (out, steps, _) = run(&frame, &mut toy, &preset.config(), 11);
        let last = steps.last().unwrap();
        let grid = frame.grid;
        // The plane at each pixel's source coordinate (align_corners=False, clamped at 0).
        let src = |o: usize| ((o as f32 + 0.5) / 4.0 - 0.5).max(0.0);
        for y in 0..grid.height() {
            for x in 0..grid.width() {
                let (sy, sx) = (src(y).min((grid.h() - 1) as f32), src(x).min((grid.w() - 1) as f32));
                let want = px(5.0 + 1.25 * sy + 0.75 * sx);
                let p = y * grid.width() + x;
                // 0.5 px: the toy's `gain·W` term pulls toward two-hot's bin d/4, which the
                // upsampling places 1.5 px lower (DESIGN §1.2's half-bin offset).
                assert!(
                    (out[p] - want).abs() < 0.5,
                    "{preset}: out {} vs {want} at ({y},{x})",
                    out[p]
                );
                assert!(
                    (last[p] - want).abs() < 0.5,
                    "{preset}: last step {} vs {want}",
                    last[p]
                );
            }
        }
    }
}

#[test]
fn weights_integrate_as_specified() {
    let frame = Frame::new(4, 5);
    let mut toy = Toy::new(frame.field());
    toy.gain = 3.0;
    toy.base_offset = 2.0;
    let config = Preset::AcvnetSceneflow.config();
    let (out, steps, base) = run(&frame, &mut toy, &config, 5);
    assert_eq!(steps.len(), 5);
    assert_eq!(toy.calls, 6, "base + 5 filtered passes");
    for p in 0..out.len() {
        let want = 0.5 * base[p] + 0.2 * steps[3][p] + 0.3 * steps[4][p];
        assert!((out[p] - want).abs() < 1e-4, "pixel {p}: {} vs {want}", out[p]);
    }
    // Without integration the output is the last step alone.
    let mut toy = Toy::new(frame.field());
    toy.gain = 3.0;
    let (out, steps, _) = run(&frame, &mut toy, &config.without_integration(), 5);
    assert_eq!(out, *steps.last().unwrap());
    // No iteration: one filtered pass, no base.
    let mut toy = Toy::new(frame.field());
    let (out, steps, _) = run(&frame, &mut toy, &Preset::NoIteration.config(), 5);
    assert_eq!(toy.calls, 1);
    assert_eq!(out, steps[0]);
}

#[test]
fn same_seed_same_bits_other_seed_differs() {
    let frame = Frame::new(4, 6);
    for preset in [
        Preset::Paper,
        Preset::AcvnetSceneflow,
        Preset::PcwnetKitti12,
        Preset::IgevKitti15,
    ] {
        let go = |seed| {
            let mut toy = Toy::new(frame.field());
            toy.gain = 4.0;
            toy.kappa = 0.05; // a flat cost: the filter, hence the noise, shapes the answer
            toy.base_offset = 3.0; // base disagrees: renewal draws are used
            run(&frame, &mut toy, &preset.config(), seed).0
        };
        let (a, b, c) = (go(1), go(1), go(2));
        assert!(
            a.iter().zip(&b).all(|(x, y)| x.to_bits() == y.to_bits()),
            "{preset}: same seed differs"
        );
        assert!(a != c, "{preset}: another seed gives the same output");
    }
}

/// Renewal resets exactly the cells whose 2×2 centre block has no pixel passing
/// `|d − d_base| < τ_base && u < τ_unc`; the reset value is the renewal draw.
#[test]
fn renewal_resets_exactly_the_failing_cells() {
    let frame = Frame::new(4, 6);
    let grid = frame.grid;
    let cells = grid.cells();
    let mut toy = Toy::new(frame.field());
    toy.kappa = 2.0;
    let config = Config {
        steps: 2,
        weights: dv_core::config::Weights::from_slice(&[0.5, 0.25, 0.25]).unwrap(),
        renewal: Some(Renewal {
            tau_base: 1.0,
            tau_unc: 3.0,
            value: Value::Uniform,
        }),
        ..Preset::AcvnetSceneflow.config()
    };
    let sentinel = 0.123_456_7f32;
    // Draw order: (start is two-hot: none) step 1 DDIM noise, step 1 renewal draw.
    let mut recorded = vec![0.0f32; L * cells];
    recorded.extend(std::iter::repeat_n(sentinel, L * cells));
    let sampler = Sampler::<L>::new(config.clone(), TimeBias::new(&frame.bias).unwrap()).unwrap();
    let mut slab = vec![0.0; Workspace::<L>::len(grid, &config)];
    let mut ws = Workspace::<L>::new(grid, &config, &mut slab).unwrap();
    type Seen = (Vec<f32>, Vec<f32>, Vec<f32>, Vec<f32>); // d, u, reliable, W per step
    let mut seen: Vec<Seen> = Vec::new();
    let mut agg = Split(toy);
    let mut replay = Replay::new(&recorded);
    sampler
        .run_observed(&frame.view(), &mut agg, &mut replay, &mut ws, |r| {
            seen.push((
                r.disparity.to_vec(),
                r.uncertainty.to_vec(),
                r.reliable.to_vec(),
                r.filter.to_vec(),
            ))
        })
        .unwrap();
    assert_eq!(replay.remaining(), 0, "exactly the documented draws were consumed");
    let base = ws.base_disparity().expect("an observed run keeps the base").to_vec();
    let (d, u, reliable, _) = &seen[0];
    let width = grid.width();
    let mut n_fail = 0;
    for i in 0..grid.h() {
        for j in 0..grid.w() {
            let keep = |y: usize, x: usize| {
                let p = y * width + x;
                (d[p] - base[p]).abs() < 1.0 && u[p] < 3.0
            };
            let (y, x) = (4 * i + 1, 4 * j + 1);
            let ok = keep(y, x) || keep(y, x + 1) || keep(y + 1, x) || keep(y + 1, x + 1);
            let cell = i * grid.w() + j;
            assert_eq!(reliable[cell] == 1.0, ok, "cell ({i},{j})");
            // Step 2's filter shows the state: W = (clamp(x) + 1)/2 with b(t) = 0.
            let w_next = &seen[1].3;
            let reset = (0..L).all(|l| w_next[l * cells + cell] == (sentinel + 1.0) * 0.5);
            assert_eq!(reset, !ok, "cell ({i},{j}) reset={reset} reliable={ok}");
            n_fail += (!ok) as usize;
        }
    }
    assert!(
        n_fail > 0 && n_fail < cells,
        "the test must exercise both outcomes ({n_fail} failing)"
    );
}

#[test]
fn replay_runs_out_cleanly() {
    let frame = Frame::new(2, 2);
    let config = Preset::Paper.config();
    let sampler = Sampler::<L>::new(config.clone(), TimeBias::new(&frame.bias).unwrap()).unwrap();
    let mut slab = vec![0.0; Workspace::<L>::len(frame.grid, &config)];
    let mut ws = Workspace::<L>::new(frame.grid, &config, &mut slab).unwrap();
    let short = vec![0.0f32; 10];
    let err = sampler.run(
        &frame.view(),
        &mut Toy::new(frame.field()),
        &mut Replay::new(&short),
        &mut ws,
    );
    assert_eq!(err, Err(SampleError::Core(dv_core::Error::NoiseExhausted)));
}

#[test]
fn start_state_is_the_base_two_hot() {
    // With the acvnet preset the first filter is (two-hot(d_base)·2 − 1 + 1)/2 = two-hot(d_base).
    let frame = Frame::new(2, 3);
    let mut toy = Toy::new(frame.field());
    toy.kappa = 3.0;
    let config = Preset::AcvnetSceneflow.config();
    assert_eq!(config.start, Start::TwoHotBase);
    let sampler = Sampler::<L>::new(config.clone(), TimeBias::new(&frame.bias).unwrap()).unwrap();
    let mut slab = vec![0.0; Workspace::<L>::len(frame.grid, &config)];
    let mut ws = Workspace::<L>::new(frame.grid, &config, &mut slab).unwrap();
    let mut first = Vec::new();
    sampler
        .run_observed(&frame.view(), &mut toy, &mut Pcg32::new(0), &mut ws, |r| {
            if r.index == 0 {
                first = r.filter.to_vec();
            }
        })
        .unwrap();
    let cells = frame.grid.cells();
    for cell in 0..cells {
        let col: Vec<f32> = (0..L).map(|l| first[l * cells + cell]).collect();
        let sum: f32 = col.iter().sum();
        assert!((sum - 1.0).abs() < 1e-5, "cell {cell}: filter sums to {sum}");
    }
}

/// The toy whose base agrees with the filtered net only in the left half of the image.
struct Split(Toy);
impl dv_core::Aggregator for Split {
    type Error = &'static str;
    fn base(&mut self, v: &VolumeView<'_>, cost: &mut [f32]) -> Result<(), Self::Error> {
        self.0.base(v, cost)?;
        for (i, c) in cost.iter_mut().enumerate() {
            let x = i % v.w();
            if x >= v.w() / 2 {
                // Shift the base's peak by 2 bins (8 px) on the right half.
                let l = (i / v.cells()) as f32;
                let t = self.0.target[i % v.cells()] + 2.0;
                *c = -self.0.kappa * (l - t) * (l - t);
            }
        }
        Ok(())
    }
    fn filtered(&mut self, v: &VolumeView<'_>, w: &[f32], cost: &mut [f32]) -> Result<(), Self::Error> {
        self.0.filtered(v, w, cost)
    }
}

/// An aggregator recording the layout of every regression it is asked for.
struct Recording<A> {
    inner: A,
    layouts: Vec<Pixels>,
    /// Whether each regression was asked for its uncertainty.
    uncertainty: Vec<bool>,
}

impl<A: dv_core::Aggregator> dv_core::Aggregator for Recording<A> {
    type Error = A::Error;
    fn base(&mut self, v: &VolumeView<'_>, cost: &mut [f32]) -> Result<(), Self::Error> {
        self.inner.base(v, cost)
    }
    fn filtered(&mut self, v: &VolumeView<'_>, w: &[f32], cost: &mut [f32]) -> Result<(), Self::Error> {
        self.inner.filtered(v, w, cost)
    }
    fn regress<const N: usize>(
        &mut self,
        cost: &[f32],
        grid: Grid,
        pixels: Pixels,
        d: &mut [f32],
        u: Option<&mut [f32]>,
    ) -> Result<(), dv_core::Error> {
        self.layouts.push(pixels);
        self.uncertainty.push(u.is_some());
        dv_core::regress::regress_rows::<N>(cost, grid, pixels, 0..pixels.rows(grid), d, u)
    }
}

/// `run` regresses the steps nothing integrates at the cell centres only, and its outputs
/// (disparity, uncertainty, base, reliability) are bit-identical to `run_observed`'s, which
/// regresses every step at full resolution.
#[test]
fn centre_only_steps_change_no_bit() {
    use Pixels::{All, Centres};
    let frame = Frame::new(4, 6);
    let acv = Preset::AcvnetSceneflow;
    let cases = [
        (
            acv.to_string(),
            acv.config(),
            vec![All, Centres, Centres, Centres, All, All],
        ),
        (
            "pcwnet".into(),
            Preset::PcwnetKitti12.config(),
            vec![All, Centres, Centres, All],
        ),
        ("igev".into(), Preset::IgevKitti15.config(), vec![All, All, All]),
        (
            "paper".into(),
            Preset::Paper.config(),
            vec![All, Centres, Centres, Centres, All, All],
        ),
        ("no-iteration".into(), Preset::NoIteration.config(), vec![All]),
        // Without renewal only the last step's uncertainty is asked for (it is the output's).
        (
            "acvnet without renewal".into(),
            acv.config().without_renewal(),
            vec![All, Centres, Centres, Centres, All, All],
        ),
        (
            "3 steps without renewal".into(),
            Config::ablation_steps(3).unwrap().without_renewal(),
            vec![All, Centres, All, All],
        ),
        // Without integration the base too is read at the centres only (start and renewal).
        (
            "acvnet without integration".into(),
            acv.config().without_integration(),
            vec![Centres, Centres, Centres, Centres, Centres, All],
        ),
        (
            "3 steps without renewal or integration".into(),
            Config::ablation_steps(3)
                .unwrap()
                .without_renewal()
                .without_integration(),
            vec![Centres, Centres, Centres, All],
        ),
    ];
    for (preset, config, want) in cases {
        let sampler = Sampler::<L>::new(config.clone(), TimeBias::new(&frame.bias).unwrap()).unwrap();
        let go = |observe: bool| {
            let mut toy = Toy::new(frame.field());
            toy.kappa = 8.0;
            // Some cells pass renewal's test, some do not.
            let mut agg = Recording {
                inner: Split(toy),
                layouts: Vec::new(),
                uncertainty: Vec::new(),
            };
            let mut slab = vec![0.0; Workspace::<L>::len(frame.grid, &config)];
            let mut ws = Workspace::<L>::new(frame.grid, &config, &mut slab).unwrap();
            let mut noise = Pcg32::new(3);
            if observe {
                sampler.run_observed(&frame.view(), &mut agg, &mut noise, &mut ws, |_| {})
            } else {
                sampler.run(&frame.view(), &mut agg, &mut noise, &mut ws)
            }
            .unwrap();
            let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            let out = [ws.disparity(), ws.uncertainty(), ws.reliable()].map(bits);
            (out, ws.base_disparity().map(bits), agg.layouts, agg.uncertainty)
        };
        let ((fast, fast_base, layouts, with_u), (observed, observed_base, every, _)) = (go(false), go(true));
        assert_eq!(layouts, want, "{preset}: layouts");
        // The full-resolution base exists when it was computed, and is the same then.
        assert_eq!(
            fast_base.is_some(),
            want[0] == All && config.needs_base(),
            "{preset}: base kept"
        );
        assert_eq!(
            observed_base.is_some(),
            config.needs_base(),
            "{preset}: observed base kept"
        );
        if let Some(b) = &fast_base {
            assert_eq!(Some(b), observed_base.as_ref(), "{preset}: base differs");
        }
        // The base's uncertainty feeds nothing; every step's does with renewal, the last
        // step's always (the output).
        let has_base = config.needs_base();
        let last = want.len() - 1;
        let want_u: Vec<bool> = (0..want.len())
            .map(|i| !(has_base && i == 0) && (config.renewal.is_some() || i == last))
            .collect();
        assert_eq!(with_u, want_u, "{preset}: uncertainty requests");
        assert!(every.iter().all(|&p| p == All), "{preset}: observed run");
        assert_eq!(fast, observed, "{preset}: outputs differ");
        let reliable = &fast[2];
        let kept = reliable.iter().filter(|&&r| r != 0).count();
        assert!(
            config.renewal.is_none() || (0 < kept && kept < reliable.len()),
            "{preset}: {kept} reliable"
        );
    }
}
