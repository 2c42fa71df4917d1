//! The 640×480 frame (grid 120×160, L = 48) that both criterion benches time — dv-core's
//! math and dv-kernels' layers (which includes this file): its grid, seeded Gaussian buffers
//! and the benchmark group, one throughput unit a pixel.

use criterion::{measurement::WallTime, BenchmarkGroup, Criterion, Throughput};
use dv_core::{Grid, NoiseSource, Pcg32};

/// Disparity levels at 1/4 resolution.
pub const L: usize = 48;

/// The frame's grid and the generator of its buffers.
pub struct Frame {
    /// 640×480 at 1/4 resolution.
    pub grid: Grid,
    /// The seeded generator (its Gaussian fills are the buffers' values).
    pub rng: Pcg32,
}

impl Frame {
    /// The frame, its generator seeded with 1.
    pub fn new() -> Frame {
        Frame {
            grid: Grid::from_image(480, 640).unwrap(),
            rng: Pcg32::new(1),
        }
    }

    /// `n` Gaussian values.
    pub fn rand(&mut self, n: usize) -> Vec<f32> {
        let mut v = vec![0.0f32; n];
        self.rng.fill_gaussian(&mut v).unwrap();
        v
    }

    /// The benchmark group `640x480`: ten samples, throughput in pixels.
    pub fn group<'c>(&self, c: &'c mut Criterion) -> BenchmarkGroup<'c, WallTime> {
        let mut g = c.benchmark_group("640x480");
        g.throughput(Throughput::Elements(self.grid.pixels() as u64));
        g.sample_size(10);
        g
    }
}
