//! Anytime inference (DESIGN §1.7): a budget that cuts the schedule after `k` steps gives step
//! `k` of the full run, bit for bit, and never changes a run it lets finish. Warm starts
//! (DESIGN §1.8): the base pass's own map as the prior changes no bit; another prior is used.

mod common;
use common::Toy;
use dv_core::config::{Config, Preset, Start};
use dv_core::{Grid, MaxSteps, Pcg32, Sampler, TimeBias, VolumeData, VolumeView, Workspace, T};

const L: usize = 48;

/// A 16×24 frame whose toy cost peaks on a slanted plane, with a filter gain so every step
/// differs from the last.
struct Frame {
    grid: Grid,
    volume: Vec<f32>,
    bias: Vec<[f32; L]>,
}

impl Frame {
    fn new() -> Self {
        let grid = Grid::new(4, 6).unwrap();
        Frame {
            grid,
            volume: vec![0.0; L * grid.cells()],
            bias: vec![[0.0; L]; T],
        }
    }

    fn view(&self) -> VolumeView<'_> {
        VolumeView::new(VolumeData::F32(&self.volume), 1, L, self.grid.h(), self.grid.w()).unwrap()
    }

    fn toy(&self) -> Toy {
        let w = self.grid.w();
        let field = (0..self.grid.cells())
            .map(|i| 5.0 + 1.25 * (i / w) as f32 + 0.75 * (i % w) as f32)
            .collect();
        let mut toy = Toy::new(field);
        toy.gain = 2.0;
        toy.base_offset = 0.7;
        toy
    }

    fn sampler(&self, config: &Config) -> Sampler<'_, L> {
        Sampler::<L>::new(config.clone(), TimeBias::new(&self.bias).unwrap()).unwrap()
    }
}

/// What one run leaves: (disparity, uncertainty, base when full, steps run).
type Run = (Vec<f32>, Vec<f32>, Option<Vec<f32>>, usize);

fn anytime(frame: &Frame, config: &Config, budget: &mut impl dv_core::Budget) -> Run {
    let mut slab = vec![0.0; Workspace::<L>::len(frame.grid, config)];
    let mut ws = Workspace::<L>::new(frame.grid, config, &mut slab).unwrap();
    let done = frame
        .sampler(config)
        .run_anytime(&frame.view(), &mut frame.toy(), &mut Pcg32::new(3), &mut ws, budget)
        .unwrap();
    let base = ws.base_disparity().map(<[f32]>::to_vec);
    (ws.disparity().to_vec(), ws.uncertainty().to_vec(), base, done)
}

/// Per step of a full run: (disparity, uncertainty).
type Steps = Vec<(Vec<f32>, Vec<f32>)>;

/// The full run's steps, its base and its output.
fn observed(frame: &Frame, config: &Config) -> (Steps, Vec<f32>, Vec<f32>) {
    let mut slab = vec![0.0; Workspace::<L>::len(frame.grid, config)];
    let mut ws = Workspace::<L>::new(frame.grid, config, &mut slab).unwrap();
    let mut steps = Vec::new();
    frame
        .sampler(config)
        .run_observed(&frame.view(), &mut frame.toy(), &mut Pcg32::new(3), &mut ws, |r| {
            steps.push((r.disparity.to_vec(), r.uncertainty.to_vec()))
        })
        .unwrap();
    let base = ws.base_disparity().map(<[f32]>::to_vec).unwrap_or_default();
    (steps, base, ws.disparity().to_vec())
}

fn configs() -> Vec<(&'static str, Config)> {
    let acv = Preset::AcvnetSceneflow.config();
    vec![
        ("acvnet-sceneflow", acv.clone()),
        (
            "acvnet without renewal or integration",
            acv.without_renewal().without_integration(),
        ),
        ("pcwnet-kitti12", Preset::PcwnetKitti12.config()),
        ("igev-kitti15", Preset::IgevKitti15.config()),
        ("paper", Preset::Paper.config()),
    ]
}

#[test]
fn an_unlimited_budget_changes_no_bit() {
    let frame = Frame::new();
    for (name, config) in configs() {
        let (_, _, full) = observed(&frame, &config);
        let (d, _, _, done) = anytime(&frame, &config, &mut MaxSteps(usize::MAX));
        assert_eq!(done, config.steps, "{name}");
        assert_eq!(d, full, "{name}: an uncut run must be the plain run's bits");
    }
}

#[test]
fn a_cut_after_k_steps_is_step_k_alone() {
    let frame = Frame::new();
    for (name, config) in configs() {
        let (steps, base, full) = observed(&frame, &config);
        for k in 1..config.steps {
            let (d, u, _, done) = anytime(&frame, &config, &mut MaxSteps(k));
            assert_eq!(done, k, "{name}, k = {k}");
            assert_eq!(d, steps[k - 1].0, "{name}, k = {k}: disparity");
            assert_eq!(u, steps[k - 1].1, "{name}, k = {k}: uncertainty");
            // The cut changes the answer (the toy's steps differ), so the test can fail.
            assert_ne!(d, full, "{name}, k = {k}");
        }
        // Cut before the first step: the base network's answer, at every pixel.
        let (d, u, b, done) = anytime(&frame, &config, &mut MaxSteps(0));
        assert_eq!(done, 0, "{name}");
        assert_eq!(d, base, "{name}: cut at 0 is the base");
        assert_eq!(b.as_deref(), Some(&base[..]), "{name}: the base map is whole");
        assert!(u.iter().all(|v| v.is_finite() && *v >= 0.0), "{name}: base uncertainty");
        assert!(u.iter().any(|v| *v > 0.0), "{name}: the base uncertainty is computed");
    }
}

#[test]
fn the_budget_is_asked_once_per_pass_but_the_last() {
    let frame = Frame::new();
    let config = Preset::AcvnetSceneflow.config();
    let mut asked = Vec::new();
    let (_, _, _, done) = anytime(&frame, &config, &mut |k: usize| {
        asked.push(k);
        true
    });
    assert_eq!(done, 5);
    assert_eq!(asked, [0, 1, 2, 3, 4], "after the base and each step that has a next");
    // A "no" is final: nothing is asked after it.
    let mut asked = Vec::new();
    anytime(&frame, &config, &mut |k: usize| {
        asked.push(k);
        k < 2
    });
    assert_eq!(asked, [0, 1, 2]);
}

#[test]
fn without_a_base_the_first_step_always_runs() {
    let frame = Frame::new();
    let mut config = Config::ablation_steps(3)
        .unwrap()
        .without_renewal()
        .without_integration();
    config.start = Start::Gaussian;
    assert!(!config.needs_base());
    let (steps, _, _) = observed(&frame, &config);
    let (d, _, b, done) = anytime(&frame, &config, &mut MaxSteps(0));
    assert_eq!(done, 1);
    assert_eq!(d, steps[0].0);
    assert!(b.is_none(), "no base pass ran");
}

fn warm(
    frame: &Frame,
    config: &Config,
    prior: &[f32],
) -> Result<(Vec<f32>, usize, usize), dv_core::SampleError<&'static str>> {
    let mut slab = vec![0.0; Workspace::<L>::len(frame.grid, config)];
    let mut ws = Workspace::<L>::new(frame.grid, config, &mut slab).unwrap();
    let mut toy = frame.toy();
    let done = frame.sampler(config).run_warm(
        &frame.view(),
        &mut toy,
        &mut Pcg32::new(3),
        &mut ws,
        prior,
        &mut MaxSteps(usize::MAX),
    )?;
    Ok((ws.disparity().to_vec(), done, toy.calls))
}

#[test]
fn a_warm_start_from_the_base_map_is_the_cold_run_without_its_base_pass() {
    let frame = Frame::new();
    for (name, config) in configs() {
        let (_, base, full) = observed(&frame, &config);
        let (d, done, calls) = warm(&frame, &config, &base).unwrap();
        assert_eq!(done, config.steps, "{name}");
        assert_eq!(calls, config.steps, "{name}: no base pass ran");
        assert_eq!(d, full, "{name}: the base's own map as prior changes no bit");
        // Another prior (the base shifted by 2 px) gives another answer.
        let shifted: Vec<f32> = base.iter().map(|v| v + 2.0).collect();
        let (d2, _, _) = warm(&frame, &config, &shifted).unwrap();
        assert_ne!(d2, full, "{name}: the prior is used");
    }
}

#[test]
fn a_bad_prior_is_refused() {
    let frame = Frame::new();
    let config = Preset::AcvnetSceneflow.config();
    let n = frame.grid.pixels();
    assert!(warm(&frame, &config, &vec![1.0; n - 1]).is_err(), "wrong length");
    let mut nan = vec![1.0; n];
    nan[5] = f32::NAN;
    assert!(warm(&frame, &config, &nan).is_err(), "not finite");
    assert!(warm(&frame, &config, &vec![-1.0; n]).is_err(), "negative");
}
