//! Shared test helpers: the reference vectors and a toy aggregator.
#![allow(dead_code)]

use dv_core::{Aggregator, VolumeView};
use serde_json::Value;

/// Loads `tests/vectors/<name>.json`.
pub fn vectors(name: &str) -> Value {
    let path = format!("{}/tests/vectors/{name}.json", env!("CARGO_MANIFEST_DIR"));
    serde_json::from_str(&std::fs::read_to_string(&path).expect("vector file")).expect("vector json")
}

/// Flattens nested JSON arrays of numbers, row-major.
pub fn flat(v: &Value) -> Vec<f64> {
    match v {
        Value::Array(a) => a.iter().flat_map(flat).collect(),
        Value::Number(n) => vec![n.as_f64().expect("number")],
        _ => panic!("not a number array: {v}"),
    }
}

/// Relative difference, safe at zero.
pub fn rel(a: f64, b: f64) -> f64 {
    (a - b).abs() / b.abs().max(1e-300)
}

/// A toy backbone: the cost of bin `l` at cell `i` is `−κ·(l − target[i])²` (a logit that
/// peaks at a known bin field), plus `gain·W` in the filtered pass, so the filter matters.
pub struct Toy {
    pub target: Vec<f32>,
    pub kappa: f32,
    pub gain: f32,
    pub base_offset: f32,
    pub calls: usize,
}

impl Toy {
    pub fn new(target: Vec<f32>) -> Self {
        Toy {
            target,
            kappa: 0.5,
            gain: 0.0,
            base_offset: 0.0,
            calls: 0,
        }
    }
    fn fill(&self, cells: usize, cost: &mut [f32], offset: f32) {
        for (i, c) in cost.iter_mut().enumerate() {
            let (l, cell) = (i / cells, i % cells);
            let d = l as f32 - self.target[cell] - offset;
            *c = -self.kappa * d * d;
        }
    }
}

impl Aggregator for Toy {
    type Error = &'static str;
    fn base(&mut self, v: &VolumeView<'_>, cost: &mut [f32]) -> Result<(), Self::Error> {
        self.calls += 1;
        self.fill(v.cells(), cost, self.base_offset);
        Ok(())
    }
    fn filtered(&mut self, v: &VolumeView<'_>, w: &[f32], cost: &mut [f32]) -> Result<(), Self::Error> {
        self.calls += 1;
        self.fill(v.cells(), cost, 0.0);
        for (c, &wv) in cost.iter_mut().zip(w) {
            *c += self.gain * wv;
        }
        Ok(())
    }
}
