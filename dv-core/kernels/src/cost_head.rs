//! The aggregator's head: a 3×3×3 convolution (stride 1, zero padding 1) from `C` feature
//! channels to the one-channel logit cost.
//!
//! Why it lives here rather than in the graph: a convolution with one output channel is a
//! matrix product with one row, and tract's matrix kernels compute 16 rows at a time, so the
//! head of the reference aggregator took 115 of its 522 ms a pass at 640×480 (`/head` conv
//! plus its padding) for 0.2 GMAC. Written as row `axpy`s over the image width it
//! vectorises on any SIMD width. `dv-tract` peels such a trailing convolution off a graph at
//! plan time (when it finds one) and runs it here.
//!
//! ```
//! use dv_kernels::cost_head::CostHead;
//! // Two channels; the centre tap of channel 1 copies it, bias 0.5.
//! let mut weights = [0.0f32; 2 * 27];
//! weights[27 + 13] = 1.0;
//! let head = CostHead::new(&weights, 0.5)?;
//! let (levels, rows, cols) = (2, 3, 4);
//! let x: Vec<f32> = (0..2 * levels * rows * cols).map(|i| i as f32).collect();
//! let mut cost = vec![0.0f32; levels * rows * cols];
//! head.run(&x, (levels, rows, cols), 0..levels, &mut cost)?;
//! assert_eq!(cost[5], x[levels * rows * cols + 5] + 0.5);
//! # Ok::<(), dv_core::Error>(())
//! ```

use core::ops::Range;
use dv_core::error::{check_len, Error};

/// Taps of one channel's 3×3×3 kernel.
pub const TAPS: usize = 27;

/// The head's weights (`[C][3][3][3]`, depth then rows then columns) and bias.
#[derive(Debug, Clone, Copy)]
pub struct CostHead<'a> {
    weights: &'a [f32],
    bias: f32,
}

impl<'a> CostHead<'a> {
    /// A head over `weights.len() / 27` channels; the weights and bias must be finite.
    pub fn new(weights: &'a [f32], bias: f32) -> Result<Self, Error> {
        if weights.is_empty() || !weights.len().is_multiple_of(TAPS) {
            return Err(Error::Dimensions("head weights must be C·27 values, C ≥ 1"));
        }
        if !bias.is_finite() || !weights.iter().all(|w| w.is_finite()) {
            return Err(Error::NonFinite("head weights"));
        }
        Ok(CostHead { weights, bias })
    }

    /// Input channels `C`.
    pub fn channels(&self) -> usize {
        self.weights.len() / TAPS
    }

    /// Output levels `planes` of the cost for `x` (`[C][levels][rows][cols]`): `out` holds
    /// exactly those planes (`planes.len()·rows·cols`). Each output value is summed in the
    /// same order whatever the split into plane bands (one per thread) or the instruction set,
    /// so every split gives bit-identical values.
    pub fn run(
        &self,
        x: &[f32],
        (levels, rows, cols): (usize, usize, usize),
        planes: Range<usize>,
        out: &mut [f32],
    ) -> Result<(), Error> {
        if levels == 0 || rows == 0 || cols == 0 {
            return Err(Error::Dimensions("head input has an empty axis"));
        }
        if planes.start > planes.end || planes.end > levels {
            return Err(Error::Dimensions("head planes outside the volume"));
        }
        let plane = rows
            .checked_mul(cols)
            .ok_or(Error::Dimensions("head plane too large"))?;
        let len = self
            .channels()
            .checked_mul(levels)
            .and_then(|n| n.checked_mul(plane))
            .ok_or(Error::Dimensions("head input too large"))?;
        check_len("head input", x.len(), len)?;
        check_len("head output", out.len(), planes.len() * plane)?;
        let job = Job {
            head: *self,
            x,
            dims: (levels, rows, cols),
            planes,
            out,
        };
        planes_any(job);
        Ok(())
    }
}

/// A head convolution with its lengths checked.
struct Job<'a> {
    head: CostHead<'a>,
    x: &'a [f32],
    dims: (usize, usize, usize),
    planes: Range<usize>,
    out: &'a mut [f32],
}

dv_core::simd_dispatch!(
    /// [`planes_loop`] for the best instruction set the CPU has.
    fn planes_any(job: Job<'_>) => planes_loop
);

/// Columns computed together, their sums kept in registers across all `27·C` taps.
const CHUNK: usize = 32;
/// Output rows computed together: independent chains of additions (one chunk's sums per row)
/// keep the adder busy where one row's chain would wait on each addition's latency.
const ROWS: usize = 4;

/// One plane's output rows, [`ROWS`] at a time. Every value is the bias plus, in order of
/// channel, depth tap, row tap and column tap, the products whose input lies inside the
/// volume (zero padding: skipping a tap adds exactly the zero a padded input would). Interior
/// columns go [`CHUNK`] at a time (the last chunk overlaps the one before rather than leaving
/// a remainder: recomputing a value gives the same bits); the two edge columns, and rows too
/// narrow for a chunk, go one value at a time. Grouping rows changes no value's order.
#[inline(always)]
fn planes_loop(job: Job<'_>) {
    let Job {
        head,
        x,
        dims: (levels, rows, cols),
        planes,
        out,
    } = job;
    let plane = rows * cols;
    let row_start = |c, l, y, dz, dy| row_start((levels, rows, cols), c, (l, y), (dz, dy));
    for (l, out_plane) in planes.zip(out.chunks_exact_mut(plane)) {
        let mut y0 = 0;
        while y0 < rows {
            let n = if rows - y0 >= ROWS { ROWS } else { 1 };
            if cols >= CHUNK + 2 {
                let dst = &mut out_plane[y0 * cols..(y0 + n) * cols];
                if n == ROWS {
                    row_chunks::<ROWS>(head, x, cols, dst, |c, y, dz, dy| row_start(c, l, y0 + y, dz, dy));
                } else {
                    row_chunks::<1>(head, x, cols, dst, |c, y, dz, dy| row_start(c, l, y0 + y, dz, dy));
                }
            }
            for (y, out_row) in out_plane[y0 * cols..(y0 + n) * cols].chunks_exact_mut(cols).enumerate() {
                if cols >= CHUNK + 2 {
                    // Both edge columns in one pass over the taps, each tap's two columns
                    // inside the row in order ([`value`]'s sums, without its per-tap tests).
                    let (mut first, mut last) = (head.bias, head.bias);
                    for (c, kernel) in head.weights.chunks_exact(TAPS).enumerate() {
                        for (t, k) in kernel.chunks_exact(3).enumerate() {
                            let Some(s) = row_start(c, l, y0 + y, t / 3, t % 3) else {
                                continue;
                            };
                            let (a, b) = (&x[s..s + 2], &x[s + cols - 2..s + cols]);
                            first = first + k[1] * a[0] + k[2] * a[1];
                            last = last + k[0] * b[0] + k[1] * b[1];
                        }
                    }
                    (out_row[0], out_row[cols - 1]) = (first, last);
                } else {
                    for (i, o) in out_row.iter_mut().enumerate() {
                        *o = value(head, x, (levels, rows, cols), (l, y0 + y, i));
                    }
                }
            }
            y0 += n;
        }
    }
}

/// Where input row `(c, l + dz − 1, y + dy − 1)` of a `[C][levels][rows][cols]` volume starts:
/// the row that output row `(l, y)`'s taps `dz, dy` read, or `None` off the volume.
#[inline(always)]
fn row_start(
    (levels, rows, cols): (usize, usize, usize),
    c: usize,
    (l, y): (usize, usize),
    (dz, dy): (usize, usize),
) -> Option<usize> {
    let z = (l + dz).checked_sub(1).filter(|&z| z < levels)?;
    let r = (y + dy).checked_sub(1).filter(|&r| r < rows)?;
    Some(((c * levels + z) * rows + r) * cols)
}

/// Output value `(l, y, i)` on its own, each tap's products added one at a time in the
/// order every other path keeps (the reference for narrow rows and for the tests).
#[inline(always)]
fn value(
    head: CostHead<'_>,
    x: &[f32],
    (levels, rows, cols): (usize, usize, usize),
    (l, y, i): (usize, usize, usize),
) -> f32 {
    let mut a = head.bias;
    for (c, kernel) in head.weights.chunks_exact(TAPS).enumerate() {
        for (t, k) in kernel.chunks_exact(3).enumerate() {
            let Some(start) = row_start((levels, rows, cols), c, (l, y), (t / 3, t % 3)) else {
                continue;
            };
            for (dx, k) in k.iter().enumerate() {
                if let Some(q) = (i + dx).checked_sub(1).filter(|&q| q < cols) {
                    a += k * x[start + q];
                }
            }
        }
    }
    a
}

/// The interior columns of `R` output rows (`dst`, `R·cols` values), [`CHUNK`] at a time;
/// `start(c, y, dz, dy)` is where the input row of channel `c` that row `y`'s taps `dz, dy`
/// read begins, or `None` off the volume.
#[inline(always)]
fn row_chunks<const R: usize>(
    head: CostHead<'_>,
    x: &[f32],
    cols: usize,
    dst: &mut [f32],
    start: impl Fn(usize, usize, usize, usize) -> Option<usize>,
) {
    let last = cols - 1 - CHUNK;
    let mut i = 1;
    loop {
        let mut acc = [[head.bias; CHUNK]; R];
        for (c, kernel) in head.weights.chunks_exact(TAPS).enumerate() {
            for (t, k) in kernel.chunks_exact(3).enumerate() {
                let (k0, k1, k2) = (k[0], k[1], k[2]);
                for (y, acc) in acc.iter_mut().enumerate() {
                    let Some(s) = start(c, y, t / 3, t % 3) else {
                        continue;
                    };
                    let src = &x[s + i - 1..s + i + CHUNK + 1];
                    for (j, a) in acc.iter_mut().enumerate() {
                        *a = *a + k0 * src[j] + k1 * src[j + 1] + k2 * src[j + 2];
                    }
                }
            }
        }
        for (row, acc) in dst.chunks_exact_mut(cols).zip(&acc) {
            row[i..i + CHUNK].copy_from_slice(acc);
        }
        if i == last {
            break;
        }
        i = (i + CHUNK).min(last);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testutil::lcg;

    /// The convolution written out term by term from its definition, in f64.
    fn naive(x: &[f32], w: &[f32], bias: f32, (levels, rows, cols): (usize, usize, usize)) -> Vec<f64> {
        let channels = w.len() / TAPS;
        let mut out = vec![bias as f64; levels * rows * cols];
        for l in 0..levels {
            for y in 0..rows {
                for xx in 0..cols {
                    let mut s = 0.0;
                    for c in 0..channels {
                        for (dz, dy, dx) in (0..27).map(|t| (t / 9, t / 3 % 3, t % 3)) {
                            let (z, r, q) = (l + dz, y + dy, xx + dx);
                            if z < 1 || r < 1 || q < 1 || z > levels || r > rows || q > cols {
                                continue;
                            }
                            let v = x[((c * levels + z - 1) * rows + r - 1) * cols + q - 1];
                            s += f64::from(w[c * 27 + dz * 9 + dy * 3 + dx]) * f64::from(v);
                        }
                    }
                    out[(l * rows + y) * cols + xx] += s;
                }
            }
        }
        out
    }

    #[test]
    fn matches_the_definition_on_odd_sizes() {
        // Includes one-column and one-row volumes (both edge paths at once).
        for &(c, dims) in &[
            (3, (5, 4, 7)),
            (2, (1, 1, 1)),
            (1, (3, 1, 5)),
            (4, (2, 6, 1)),
            (8, (6, 5, 33)),
        ] {
            let (l, r, q) = dims;
            let x = lcg(1, c * l * r * q);
            let w = lcg(2, c * 27);
            let head = CostHead::new(&w, 0.25).unwrap();
            let mut out = vec![0.0f32; l * r * q];
            head.run(&x, dims, 0..l, &mut out).unwrap();
            for (i, (a, b)) in out.iter().zip(naive(&x, &w, 0.25, dims)).enumerate() {
                // 27·C products of |·| ≤ 0.25: f32 summation error well under 1e-5.
                assert!((f64::from(*a) - b).abs() < 1e-5, "{c} {dims:?} [{i}] {a} vs {b}");
            }
        }
    }

    #[test]
    fn every_path_gives_the_one_value_forms_bits() {
        // Wide rows (chunks, edges) with row groups and a remainder row; narrow rows.
        for &(c, dims) in &[(3, (3, 6, 70)), (2, (2, 5, 33)), (8, (4, 9, 40))] {
            let (l, r, q) = dims;
            let x = lcg(7, c * l * r * q);
            let w = lcg(8, c * 27);
            let head = CostHead::new(&w, -0.2).unwrap();
            let mut out = vec![0.0f32; l * r * q];
            head.run(&x, dims, 0..l, &mut out).unwrap();
            for (n, &got) in out.iter().enumerate() {
                let want = value(head, &x, dims, (n / (r * q), n / q % r, n % q));
                assert_eq!(got.to_bits(), want.to_bits(), "{c} {dims:?} [{n}]");
            }
        }
    }

    #[test]
    fn row_groups_give_one_rows_bits() {
        let (c, levels, rows, cols) = (3, 4, 6, 70);
        let x = lcg(5, c * levels * rows * cols);
        let w = lcg(6, c * 27);
        let head = CostHead::new(&w, 0.3).unwrap();
        let start = |l, y, c, dz, dy| row_start((levels, rows, cols), c, (l, y), (dz, dy));
        for (l, y0) in [(0, 0), (1, 1), (3, 2)] {
            let mut grouped = vec![0.0f32; ROWS * cols];
            row_chunks::<ROWS>(head, &x, cols, &mut grouped, |c, y, dz, dy| start(l, y0 + y, c, dz, dy));
            for (y, want) in grouped.chunks_exact(cols).enumerate() {
                let mut one = vec![0.0f32; cols];
                row_chunks::<1>(head, &x, cols, &mut one, |c, _, dz, dy| start(l, y0 + y, c, dz, dy));
                assert_eq!(one[1..cols - 1], want[1..cols - 1], "plane {l} row {}", y0 + y);
            }
        }
    }

    #[test]
    fn plane_bands_are_bit_identical() {
        let dims = (7, 5, 19);
        let x = lcg(3, 4 * 7 * 5 * 19);
        let w = lcg(4, 4 * 27);
        let head = CostHead::new(&w, -0.1).unwrap();
        let mut whole = vec![0.0f32; 7 * 95];
        head.run(&x, dims, 0..7, &mut whole).unwrap();
        let mut banded = vec![0.0f32; 7 * 95];
        let (a, b) = banded.split_at_mut(3 * 95);
        head.run(&x, dims, 0..3, a).unwrap();
        head.run(&x, dims, 3..7, b).unwrap();
        assert_eq!(whole, banded);
    }

    #[test]
    fn refuses_bad_shapes_and_values() {
        let w = [0.0f32; 27];
        assert!(matches!(CostHead::new(&w[..26], 0.0), Err(Error::Dimensions(_))));
        assert!(matches!(CostHead::new(&[], 0.0), Err(Error::Dimensions(_))));
        assert!(matches!(CostHead::new(&w, f32::NAN), Err(Error::NonFinite(_))));
        let head = CostHead::new(&w, 0.0).unwrap();
        let x = [0.0f32; 24];
        let mut out = [0.0f32; 24];
        assert!(matches!(
            head.run(&x, (2, 3, 4), 0..2, &mut out[..23]),
            Err(Error::BufferSize { .. })
        ));
        assert!(matches!(
            head.run(&x[..23], (2, 3, 4), 0..2, &mut out),
            Err(Error::BufferSize { .. })
        ));
        assert!(matches!(
            head.run(&x, (2, 3, 4), 1..3, &mut out[..12]),
            Err(Error::Dimensions(_))
        ));
        assert!(matches!(
            head.run(&x, (0, 3, 4), 0..0, &mut out[..0]),
            Err(Error::Dimensions(_))
        ));
        assert!(matches!(
            head.run(&x, (usize::MAX, 3, 4), 0..1, &mut out[..12]),
            Err(Error::Dimensions(_))
        ));
    }
}
