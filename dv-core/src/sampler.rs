//! The DiffuVolume reverse process for one frame (paper §3.3; DESIGN §1.4).
//!
//! Generic over the backbone ([`Aggregator`]) and the randomness ([`NoiseSource`]), so the
//! loop is tested on the host with a toy aggregator and a bare-metal user can plug an NPU.

use crate::config::{Config, EpsFrom, Start};
use crate::ddim::{EpsCoef, StepCoef};
use crate::error::{check_len, Error, SampleError};
use crate::filter::TimeBias;
use crate::grid::{Grid, Map, Pixels};
use crate::noise::NoiseSource;
use crate::renewal::{self, Value};
use crate::schedule::{DdimStep, Schedule, MAX_STEPS};
use crate::volume::VolumeView;
use crate::workspace::Workspace;
use crate::{filter, integrate, regress, twohot};
use heapless::Vec;

/// The cost-aggregation network: maps the volume (and the filter) to a one-channel cost
/// `[L][h][w]`, a logit (larger = more likely).
pub trait Aggregator {
    /// The implementation's error.
    type Error;
    /// The base (unfiltered) network's cost.
    fn base(&mut self, volume: &VolumeView<'_>, cost: &mut [f32]) -> Result<(), Self::Error>;
    /// The DiffuVolume network's cost on `V ⊙ W`; `filter` is `W`, `[L][h][w]`, broadcast over
    /// channels. An implementation may form the product itself or hand both to its graph.
    fn filtered(&mut self, volume: &VolumeView<'_>, filter: &[f32], cost: &mut [f32]) -> Result<(), Self::Error>;
    /// The fused regression of a cost into disparity and (when asked) uncertainty at the
    /// pixels of layout `pixels` (DESIGN §3), run after every pass. The default is [`regress::regress_rows`] over
    /// all rows on the calling thread; an implementation with threads can split the rows.
    fn regress<const L: usize>(
        &mut self,
        cost: &[f32],
        grid: Grid,
        pixels: Pixels,
        disparity: &mut [f32],
        uncertainty: Option<&mut [f32]>,
    ) -> Result<(), Error> {
        regress::regress_rows::<L>(cost, grid, pixels, 0..pixels.rows(grid), disparity, uncertainty)
    }
}

/// What the observer sees after each step's regression.
#[derive(Debug, Clone, Copy)]
pub struct StepReport<'a> {
    /// Step number, from 0.
    pub index: usize,
    /// The step's time `t`.
    pub t: usize,
    /// The next time (`-1` on the last step).
    pub t_next: i32,
    /// The step's filter `W` (`[L][h][w]`).
    pub filter: &'a [f32],
    /// The step's disparity (full resolution: [`Sampler::run_observed`] regresses every step
    /// at every pixel).
    pub disparity: &'a [f32],
    /// The step's uncertainty (full resolution).
    pub uncertainty: &'a [f32],
    /// The cumulative reliability mask after this step (`h·w`).
    pub reliable: &'a [f32],
}

/// Anytime inference (DESIGN §1.7): asked after each aggregator pass, before its regression,
/// whether the sampler may run another DDIM step. Answering `false` makes the pass just run
/// the last one: its regression, alone, is the output (the integration weights belong to the
/// whole schedule, so a cut-short run does not integrate). The result depends only on the
/// answers, so a frame cut after `k` steps is deterministic given `k`.
pub trait Budget {
    /// `done` DDIM steps have run (0: only the base pass); may step `done + 1` run?
    fn another(&mut self, done: usize) -> bool;
}

/// Every step of the schedule: [`Sampler::run`]'s budget.
#[derive(Debug, Clone, Copy, Default)]
pub struct Unlimited;

impl Budget for Unlimited {
    fn another(&mut self, _done: usize) -> bool {
        true
    }
}

/// At most this many DDIM steps (0: the base pass alone, for a configuration that has one):
/// the step-count twin of a deadline, for tests and accuracy curves.
#[derive(Debug, Clone, Copy)]
pub struct MaxSteps(pub usize);

impl Budget for MaxSteps {
    fn another(&mut self, done: usize) -> bool {
        done < self.0
    }
}

impl<F: FnMut(usize) -> bool> Budget for F {
    fn another(&mut self, done: usize) -> bool {
        self(done)
    }
}

/// A validated configuration with its DDIM coefficients and the bundle's time-bias table.
#[derive(Debug, Clone)]
pub struct Sampler<'b, const L: usize> {
    config: Config,
    steps: Vec<DdimStep, MAX_STEPS>,
    bias: TimeBias<'b, L>,
}

fn finite(what: &'static str, v: &[f32]) -> Result<(), Error> {
    // A branch-free AND over each block vectorises; `all` alone stops per element.
    if v.chunks(1024).all(|b| b.iter().fold(true, |ok, x| ok & x.is_finite())) {
        Ok(())
    } else {
        Err(Error::NonFinite(what))
    }
}

impl<'b, const L: usize> Sampler<'b, L> {
    /// Validates `config` and precomputes its schedule.
    pub fn new(config: Config, bias: TimeBias<'b, L>) -> Result<Self, Error> {
        config.validate()?;
        let steps = Schedule::cosine().ddim(config.steps, config.eta)?;
        Ok(Sampler { config, steps, bias })
    }

    /// The configuration.
    pub fn config(&self) -> &Config {
        &self.config
    }

    /// The DDIM steps it runs.
    pub fn steps(&self) -> &[DdimStep] {
        &self.steps
    }

    /// Runs one frame; the result is in `ws` ([`Workspace::disparity`], [`Workspace::uncertainty`]).
    ///
    /// Steps whose full-resolution disparity nothing uses (integration weight 0, not the last)
    /// are regressed at the cell centres only ([`Pixels::Centres`]), and without renewal only
    /// the last step's uncertainty is computed; the result is bit-identical to
    /// [`Sampler::run_observed`]'s.
    pub fn run<A: Aggregator, N: NoiseSource>(
        &self,
        volume: &VolumeView<'_>,
        agg: &mut A,
        noise: &mut N,
        ws: &mut Workspace<'_, L>,
    ) -> Result<(), SampleError<A::Error>> {
        self.sample(volume, agg, noise, ws, false, None, &mut Unlimited, |_| {})
            .map(|_| ())
    }

    /// [`Sampler::run`] under a [`Budget`]: returns how many DDIM steps ran (0: the base pass
    /// alone; a configuration without a base always runs its first step). With every answer
    /// `true` the result is [`Sampler::run`]'s, bit for bit; cut after `k < S` steps it is
    /// step `k`'s disparity and uncertainty as [`Sampler::run_observed`] reports them.
    pub fn run_anytime<A: Aggregator, N: NoiseSource, B: Budget + ?Sized>(
        &self,
        volume: &VolumeView<'_>,
        agg: &mut A,
        noise: &mut N,
        ws: &mut Workspace<'_, L>,
        budget: &mut B,
    ) -> Result<usize, SampleError<A::Error>> {
        self.sample(volume, agg, noise, ws, false, None, budget, |_| {})
    }

    /// [`Sampler::run`], calling `observer` after every step (per-step disparities, the
    /// filter's entropy, …); every step is regressed at full resolution for it.
    pub fn run_observed<A: Aggregator, N: NoiseSource, F: FnMut(&StepReport<'_>)>(
        &self,
        volume: &VolumeView<'_>,
        agg: &mut A,
        noise: &mut N,
        ws: &mut Workspace<'_, L>,
        observer: F,
    ) -> Result<(), SampleError<A::Error>> {
        self.sample(volume, agg, noise, ws, true, None, &mut Unlimited, observer)
            .map(|_| ())
    }

    /// A warm start (DESIGN §1.8): [`Sampler::run_anytime`] with `prior` (a full-resolution
    /// disparity of the grid's pixels, finite and ≥ 0, e.g. the previous video frame's) in
    /// place of the base pass, as the start state and as `d_base` for renewal and integration.
    /// No base pass runs, so the budget is first asked after step 1. A configuration that
    /// does not use the base ignores `prior`. With the base pass's own map as `prior` the
    /// result is [`Sampler::run_anytime`]'s, bit for bit.
    pub fn run_warm<A: Aggregator, N: NoiseSource, B: Budget + ?Sized>(
        &self,
        volume: &VolumeView<'_>,
        agg: &mut A,
        noise: &mut N,
        ws: &mut Workspace<'_, L>,
        prior: &[f32],
        budget: &mut B,
    ) -> Result<usize, SampleError<A::Error>> {
        self.sample(volume, agg, noise, ws, false, Some(prior), budget, |_| {})
    }

    /// [`Sampler::run_observed`] under a [`Budget`]; returns how many DDIM steps ran (see
    /// [`Sampler::run_anytime`]).
    pub fn run_observed_anytime<A: Aggregator, N: NoiseSource, B: Budget + ?Sized, F: FnMut(&StepReport<'_>)>(
        &self,
        volume: &VolumeView<'_>,
        agg: &mut A,
        noise: &mut N,
        ws: &mut Workspace<'_, L>,
        budget: &mut B,
        observer: F,
    ) -> Result<usize, SampleError<A::Error>> {
        self.sample(volume, agg, noise, ws, true, None, budget, observer)
    }

    /// The reverse process (DESIGN §1.4); `every_step_full` regresses every step at every
    /// pixel (the observer sees them), else only the steps integration or the output needs.
    /// Returns the steps run (`budget` may cut the schedule short, DESIGN §1.7).
    #[allow(clippy::too_many_arguments)]
    fn sample<A: Aggregator, N: NoiseSource, B: Budget + ?Sized, F: FnMut(&StepReport<'_>)>(
        &self,
        volume: &VolumeView<'_>,
        agg: &mut A,
        noise: &mut N,
        ws: &mut Workspace<'_, L>,
        every_step_full: bool,
        prior: Option<&[f32]>,
        budget: &mut B,
        mut observer: F,
    ) -> Result<usize, SampleError<A::Error>> {
        let grid = ws.grid;
        if volume.levels() != L || volume.h() != grid.h() || volume.w() != grid.w() {
            return Err(Error::Dimensions("volume does not match the workspace grid or L").into());
        }
        let cfg = &self.config;
        let has_base = cfg.needs_base();
        let maxdisp = regress::maxdisp(L);
        // The start's reduction and renewal read the base at the cell centres; only
        // integration (and the observer's caller, through `base_disparity`) reads every pixel.
        let base_pixels = if every_step_full || cfg.weights[0] != 0.0 || prior.is_some() {
            Pixels::All
        } else {
            Pixels::Centres
        };
        let nb = base_pixels.len(grid);
        // Set once the map is whole: a run that fails leaves no stale base behind.
        ws.base_full = false;
        if let (true, Some(p)) = (has_base, prior) {
            // A warm start (DESIGN §1.8): the given map stands for the base pass.
            check_len("prior disparity", p.len(), ws.base.len())?;
            if !p.iter().all(|d| d.is_finite() && *d >= 0.0) {
                return Err(Error::NonFinite("prior disparity").into());
            }
            ws.base.copy_from_slice(p);
            ws.base_full = true;
        } else if has_base {
            agg.base(volume, ws.cost).map_err(SampleError::Aggregator)?;
            finite("base cost", ws.cost)?;
            if !budget.another(0) {
                // Cut before the first step: the base alone is the output.
                agg.regress::<L>(ws.cost, grid, Pixels::All, ws.base, Some(ws.uncertainty))?;
                ws.base_full = true;
                integrate::accumulate(ws.output, ws.base, 1.0, true)?;
                ws.reliable.fill(0.0);
                return Ok(0);
            }
            // The base's uncertainty feeds nothing (renewal tests each step's own).
            agg.regress::<L>(ws.cost, grid, base_pixels, &mut ws.base[..nb], None)?;
            ws.base_full = base_pixels == Pixels::All;
        }
        if has_base {
            let base = Map::new("base disparity", &ws.base[..nb], base_pixels, grid)?;
            twohot::reduce(base, grid, maxdisp, ws.reduced_base)?;
            if ws.base_full {
                integrate::accumulate(ws.output, ws.base, cfg.weights[0], true)?;
            } else {
                ws.output.fill(0.0); // `0·d_base` (a regressed disparity is never negative)
            }
        }
        match cfg.start {
            Start::TwoHotBase => twohot::encode(ws.reduced_base, L, true, ws.state)?,
            Start::Gaussian => noise.fill_gaussian(ws.state)?,
        }
        if cfg.renewal.map(|r| r.value) == Some(Value::QSampleChain) {
            // The chain starts signed, in x-space (DESIGN §1.5).
            twohot::encode(ws.reduced_base, L, true, ws.chain)?;
        }
        ws.reliable.fill(0.0);

        for (i, step) in self.steps.iter().enumerate() {
            filter::compute(ws.state, self.bias.at(step.t), ws.filter)?;
            agg.filtered(volume, ws.filter, ws.cost)
                .map_err(SampleError::Aggregator)?;
            finite("filtered cost", ws.cost)?;
            // A step the budget makes the last stands alone (DESIGN §1.7).
            let cut = step.update.is_some() && !budget.another(i + 1);
            let last = cut || step.update.is_none();
            let (weight, first) = if cut {
                (1.0, true)
            } else {
                (cfg.weights[i + 1], i == 0 && !has_base)
            };
            let full = every_step_full || weight != 0.0 || last;
            let pixels = if full { Pixels::All } else { Pixels::Centres };
            let n = pixels.len(grid);
            // A step's uncertainty feeds renewal, the observer and (last step) the output;
            // without those it is not computed (~a quarter of a full regression).
            let with_u = every_step_full || cfg.renewal.is_some() || last;
            let d = &mut ws.step_disparity[..n];
            let u = with_u.then_some(&mut ws.uncertainty[..n]);
            agg.regress::<L>(ws.cost, grid, pixels, d, u)?;
            let d = Map::new("step disparity", &ws.step_disparity[..n], pixels, grid)?;
            if let Some(r) = &cfg.renewal {
                let u = Map::new("uncertainty", &ws.uncertainty[..n], pixels, grid)?;
                let base = Map::new("base disparity", &ws.base[..nb], base_pixels, grid)?;
                renewal::update_reliable(d, base, u, grid, r, ws.reliable)?;
            }
            if full {
                integrate::accumulate(ws.output, ws.step_disparity, weight, first)?;
            } else if first {
                ws.output.fill(0.0); // `0·d`: the step adds nothing
            }
            observer(&StepReport {
                index: i,
                t: step.t,
                t_next: step.t_next,
                filter: ws.filter,
                disparity: ws.step_disparity,
                uncertainty: ws.uncertainty,
                reliable: ws.reliable,
            });
            let Some(update) = step.update.filter(|_| !last) else {
                return Ok(i + 1);
            };
            twohot::reduce(d, grid, maxdisp, ws.reduced)?;
            self.advance(step, update.into(), ws, noise)?;
        }
        Ok(self.steps.len())
    }

    /// DDIM update and renewal after a step's regression and reduction: `x ← sqrt(ᾱ_next)·x̂0 + c·ε + σ·z`,
    /// then `x ← where(reliable, x, renewal value)`.
    fn advance<N: NoiseSource>(
        &self,
        step: &DdimStep,
        coef: StepCoef,
        ws: &mut Workspace<'_, L>,
        noise: &mut N,
    ) -> Result<(), Error> {
        // x̂0 = clamp(2·two-hot(d) − 1, −1, 1) from the step's reduced disparity (`ws.reduced`),
        // written over the consumed cost buffer.
        twohot::encode(ws.reduced, L, true, ws.cost)?;
        let x0 = &*ws.cost;
        let eps = EpsCoef::new(step.alpha_bar);
        noise.fill_gaussian(ws.noise)?;
        match self.config.eps_from {
            EpsFrom::Filter => {
                for (((x, &e), &a), &z) in ws.state.iter_mut().zip(ws.filter.iter()).zip(x0).zip(ws.noise.iter()) {
                    *x = coef.next(a, eps.eps(e, a), z);
                }
            }
            EpsFrom::State => {
                for ((x, &a), &z) in ws.state.iter_mut().zip(x0).zip(ws.noise.iter()) {
                    *x = coef.next(a, eps.eps(*x, a), z);
                }
            }
        }
        let Some(r) = self.config.renewal else {
            return Ok(());
        };
        let sa = libm::sqrt(step.alpha_bar) as f32;
        let sb = libm::sqrt(1.0 - step.alpha_bar) as f32;
        let value: &[f32] = match r.value {
            Value::Uniform => {
                noise.fill_uniform(ws.noise)?;
                ws.noise
            }
            Value::Gaussian => {
                noise.fill_gaussian(ws.noise)?;
                ws.noise
            }
            Value::QSampleBase => {
                noise.fill_gaussian(ws.noise)?;
                // The filter buffer is free again: it holds two-hot(d_base) for the q_sample.
                twohot::encode(ws.reduced_base, L, false, ws.filter)?;
                for (z, &p) in ws.noise.iter_mut().zip(ws.filter.iter()) {
                    *z = renewal::q_sample(p, *z, sa, sb);
                }
                ws.noise
            }
            Value::QSampleChain => {
                noise.fill_gaussian(ws.noise)?;
                for (r, &z) in ws.chain.iter_mut().zip(ws.noise.iter()) {
                    *r = renewal::renoise(*r, z, sa, sb);
                }
                ws.chain
            }
        };
        renewal::apply(ws.state, value, ws.reliable)
    }
}
