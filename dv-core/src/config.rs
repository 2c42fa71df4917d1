//! Sampler configurations: the presets of DESIGN §1.5, the paper's ablations, and validated
//! custom settings.

use crate::error::Error;
use crate::renewal::{Renewal, Value};
use crate::schedule::MAX_STEPS;
use core::fmt;
use core::str::FromStr;
use heapless::Vec;

/// Integration weights `[base, d_1 … d_S]`.
pub type Weights = Vec<f32, { MAX_STEPS + 1 }>;

/// The state the chain starts from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Start {
    /// `2·two-hot(d_base) − 1`: start from the base network's answer.
    TwoHotBase,
    /// `N(0, I)`.
    Gaussian,
}

/// Which tensor stands for `E` in `ε = (sqrt(1/ᾱ_t)·E − x̂0)/sqrt(1/ᾱ_t − 1)`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EpsFrom {
    /// The filter `W` (the released code).
    Filter,
    /// The state `x_t` (the paper).
    State,
}

/// A complete sampler configuration. Build one from a [`Preset`], adjust fields, and let
/// [`Config::validate`] (called by the sampler) check it.
#[derive(Debug, Clone, PartialEq)]
pub struct Config {
    /// DDIM steps `S` (1..=32).
    pub steps: usize,
    /// DDIM stochasticity `η` (1 in every preset).
    pub eta: f64,
    /// Start state.
    pub start: Start,
    /// Source of `E` in the ε estimate.
    pub eps_from: EpsFrom,
    /// Volume renewal; `None` disables it (and its noise draws).
    pub renewal: Option<Renewal>,
    /// `S + 1` non-negative integration weights summing to 1.
    pub weights: Weights,
}

fn weights(w: &[f32]) -> Weights {
    // Presets never exceed the capacity.
    Vec::from_slice(w).unwrap_or_default()
}

impl Config {
    /// Checks ranges and consistency; every sampler calls this before it runs.
    pub fn validate(&self) -> Result<(), Error> {
        if self.steps == 0 || self.steps > MAX_STEPS {
            return Err(Error::InvalidConfig("steps must be in 1..=32"));
        }
        if !self.eta.is_finite() || self.eta < 0.0 {
            return Err(Error::InvalidConfig("eta must be finite and >= 0"));
        }
        if self.weights.len() != self.steps + 1 {
            return Err(Error::InvalidConfig("weights must have steps + 1 entries"));
        }
        if self.weights.iter().any(|w| !w.is_finite() || *w < 0.0) {
            return Err(Error::InvalidConfig("weights must be finite and >= 0"));
        }
        let sum: f32 = self.weights.iter().sum();
        if (sum - 1.0).abs() > 1e-4 {
            return Err(Error::InvalidConfig("weights must sum to 1"));
        }
        if let Some(r) = &self.renewal {
            if r.tau_base.is_nan() || r.tau_base <= 0.0 || r.tau_unc.is_nan() || r.tau_unc <= 0.0 {
                return Err(Error::InvalidConfig(
                    "renewal thresholds must be > 0 (infinity allowed)",
                ));
            }
        }
        Ok(())
    }

    /// Whether the base network's prediction is needed (start, renewal or integration use it).
    pub fn needs_base(&self) -> bool {
        self.start == Start::TwoHotBase || self.renewal.is_some() || self.weights.first().is_some_and(|w| *w != 0.0)
    }

    /// The paper's step-count ablation on the default preset: `S` steps, weight 0.5 on the
    /// base and 0.2 / 0.3 on the last two steps (`S = 1`: 0.5 / 0.5).
    pub fn ablation_steps(steps: usize) -> Result<Config, Error> {
        if steps == 0 || steps > MAX_STEPS {
            return Err(Error::InvalidConfig("steps must be in 1..=32"));
        }
        let mut w = [0.0f32; MAX_STEPS + 1];
        w[0] = 0.5;
        if steps == 1 {
            w[1] = 0.5;
        } else {
            w[steps - 1] = 0.2;
            w[steps] = 0.3;
        }
        Ok(Config {
            steps,
            weights: weights(&w[..=steps]),
            ..Preset::AcvnetSceneflow.config()
        })
    }

    /// The same configuration without volume renewal.
    pub fn without_renewal(mut self) -> Config {
        self.renewal = None;
        self
    }

    /// Whether dense integration mixes anything into the last step's `d` (a weight other
    /// than the last is non-zero).
    pub fn integrates(&self) -> bool {
        self.weights
            .split_last()
            .is_some_and(|(_, rest)| rest.iter().any(|w| *w != 0.0))
    }

    /// The same configuration without dense integration: the last step's `d` alone.
    pub fn without_integration(mut self) -> Config {
        for w in self.weights.iter_mut() {
            *w = 0.0;
        }
        if let Some(last) = self.weights.last_mut() {
            *last = 1.0;
        }
        self
    }
}

/// The named sampler presets (DESIGN §1.5).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Preset {
    /// ACVNet on SceneFlow (the library default): 5 steps from two-hot(d_base).
    #[default]
    AcvnetSceneflow,
    /// PCWNet on KITTI 2012: 3 steps from noise, chained q_sample renewal.
    PcwnetKitti12,
    /// IGEV on KITTI 2015: 2 steps from noise, q_sample(two-hot(d_base)) renewal.
    IgevKitti15,
    /// The paper's text: 5 steps from noise, ε from x, Gaussian renewal.
    Paper,
    /// The "no iteration" ablation: one pass filtered from pure noise at t = 999.
    NoIteration,
}

impl Preset {
    /// Every preset, in documentation order.
    pub const ALL: [Preset; 5] = [
        Preset::AcvnetSceneflow,
        Preset::PcwnetKitti12,
        Preset::IgevKitti15,
        Preset::Paper,
        Preset::NoIteration,
    ];

    /// The preset's name (as in `model.toml` and on the command line).
    pub fn name(&self) -> &'static str {
        match self {
            Preset::AcvnetSceneflow => "acvnet-sceneflow",
            Preset::PcwnetKitti12 => "pcwnet-kitti12",
            Preset::IgevKitti15 => "igev-kitti15",
            Preset::Paper => "paper",
            Preset::NoIteration => "no-iteration",
        }
    }

    /// The preset's configuration.
    pub fn config(&self) -> Config {
        let renewal = |tau_base, tau_unc, value| {
            Some(Renewal {
                tau_base,
                tau_unc,
                value,
            })
        };
        match self {
            Preset::AcvnetSceneflow => Config {
                steps: 5,
                eta: 1.0,
                start: Start::TwoHotBase,
                eps_from: EpsFrom::Filter,
                renewal: renewal(1.0, 3.0, Value::Uniform),
                weights: weights(&[0.5, 0.0, 0.0, 0.0, 0.2, 0.3]),
            },
            Preset::PcwnetKitti12 => Config {
                steps: 3,
                eta: 1.0,
                start: Start::Gaussian,
                eps_from: EpsFrom::Filter,
                renewal: renewal(1.0, 1.0, Value::QSampleChain),
                weights: weights(&[0.9, 0.0, 0.0, 0.1]),
            },
            Preset::IgevKitti15 => Config {
                steps: 2,
                eta: 1.0,
                start: Start::Gaussian,
                eps_from: EpsFrom::Filter,
                renewal: renewal(5.0, f32::INFINITY, Value::QSampleBase),
                weights: weights(&[0.6, 0.1, 0.3]),
            },
            Preset::Paper => Config {
                steps: 5,
                eta: 1.0,
                start: Start::Gaussian,
                eps_from: EpsFrom::State,
                renewal: renewal(1.0, 3.0, Value::Gaussian),
                weights: weights(&[0.5, 0.0, 0.0, 0.0, 0.2, 0.3]),
            },
            Preset::NoIteration => Config {
                steps: 1,
                eta: 1.0,
                start: Start::Gaussian,
                eps_from: EpsFrom::Filter,
                renewal: None,
                weights: weights(&[0.0, 1.0]),
            },
        }
    }
}

impl fmt::Display for Preset {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Preset {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self, Error> {
        Preset::ALL
            .into_iter()
            .find(|p| p.name() == s)
            .ok_or(Error::InvalidConfig("unknown preset name"))
    }
}
