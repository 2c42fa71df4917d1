//! Winograd's minimal filtering `F(4×4, 3×3)` for the 3×3 stride-1 convolutions of
//! [`crate::conv2d`] (Lavin & Gray, "Fast Algorithms for Convolutional Neural Networks",
//! CVPR 2016): each 4×4 block of outputs is `Aᵀ [(G g Gᵀ) ⊙ (Bᵀ d B)] A` of its 6×6 input
//! patch `d`, so the channel sums become 36 matrix products (one per point of the 6×6
//! transform) of 36 multiply-adds per block and channel pair instead of the direct form's 144.
//!
//! Why: the reference encoder's eight 32 → 32 residual-block convolutions are most of its
//! time, and the direct tiles ([`crate::Conv2d`]) already run near the FMA pipes' rate on
//! AVX2. The 36 products run on the direct convolution's own register tiles (as 1×1
//! convolutions over the transformed patches); the transforms are fixed adds and exact
//! multiplies by small integers, vectorised across 32 blocks of a row at a time. Every copy
//! (portable, AVX2, AVX-512, NEON) does the same operations in the same order, so all give
//! the same bits; they differ from the direct form's bits by the transforms' rounding
//! (a few ulps of the inputs' scale, see the tests).
//!
//! ```
//! use dv_kernels::winograd::Winograd;
//! // One channel in and out, a 3×3 box sum plus 0.5, then ReLU.
//! let weights = [1.0f32; 9];
//! let mut packed = vec![0.0f32; Winograd::packed_len(1, 1)];
//! Winograd::pack(&weights, 1, 1, &mut packed)?;
//! let conv = Winograd::new(&packed, &[0.5], 1)?;
//! let x = [1.0f32, 2.0, 3.0, 4.0]; // 2×2
//! let mut out = [0.0f32; 4];
//! let mut scratch = vec![0.0f32; conv.scratch_len()];
//! conv.run(&x, (2, 2), None, true, 0..1, &mut out, &mut scratch)?;
//! assert!(out.iter().all(|&v| (v - 10.5).abs() < 1e-5)); // every output sees all four inputs
//! # Ok::<(), dv_core::Error>(())
//! ```

use crate::conv2d::{sweep, Conv2d, Job};
use crate::conv3d::Job as Job3d;
#[cfg(test)]
use crate::tile::portable;
use crate::tile::{rows_any, Rows, Tile, BLOCK};
use core::ops::Range;
use dv_core::error::{check_len, Error};
use dv_core::volume::{VolumeData, VolumeView};

/// Points of the 6×6 transform.
const POINTS: usize = 36;
/// Output blocks (4 columns each) transformed and multiplied together: a multiple of the
/// widest register tile (32 columns).
const CHUNK: usize = 32;
/// `G` of `F(4, 3)`: the 3 filter taps to the 6 transform points.
const G: [[f64; 3]; 6] = [
    [0.25, 0.0, 0.0],
    [-1.0 / 6.0, -1.0 / 6.0, -1.0 / 6.0],
    [-1.0 / 6.0, 1.0 / 6.0, -1.0 / 6.0],
    [1.0 / 24.0, 1.0 / 12.0, 1.0 / 6.0],
    [1.0 / 24.0, -1.0 / 12.0, 1.0 / 6.0],
    [0.0, 0.0, 1.0],
];

/// Transformed weights (see [`Winograd::pack`]) and biases of a 3×3 stride-1 convolution with
/// zero padding 1, the same contract as [`Conv2d::run`].
#[derive(Debug, Clone, Copy)]
pub struct Winograd<'a> {
    packed: &'a [f32],
    bias: &'a [f32],
    inputs: usize,
}

impl<'a> Winograd<'a> {
    /// f32s [`Winograd::pack`] writes for `outputs` channels of `inputs` channels.
    pub const fn packed_len(inputs: usize, outputs: usize) -> usize {
        POINTS * Conv2d::packed_len(inputs, outputs, 1)
    }

    /// Transforms `weights` (`[O][C][3][3]`, PyTorch's order) to `U = G g Gᵀ` (in f64,
    /// rounded once) and lays each point's `[O][C]` matrix out as [`Conv2d::pack`] does a
    /// 1×1 convolution's.
    pub fn pack(weights: &[f32], inputs: usize, outputs: usize, packed: &mut [f32]) -> Result<(), Error> {
        if inputs == 0 || outputs == 0 {
            return Err(Error::Dimensions("winograd convolutions need channels"));
        }
        check_len("winograd weights", weights.len(), outputs * inputs * 9)?;
        check_len(
            "winograd packed weights",
            packed.len(),
            Self::packed_len(inputs, outputs),
        )?;
        pack_points(packed, inputs, outputs, |o, c| {
            weights.get((o * inputs + c) * 9..(o * inputs + c + 1) * 9)
        });
        Ok(())
    }

    /// A convolution from `inputs` channels to `bias.len()` over `packed` (as
    /// [`Winograd::pack`] wrote it); all finite.
    pub fn new(packed: &'a [f32], bias: &'a [f32], inputs: usize) -> Result<Self, Error> {
        check_weights(packed, bias, inputs, Self::packed_len(inputs, bias.len()))?;
        Ok(Winograd { packed, bias, inputs })
    }

    /// Input channels `C`.
    pub fn inputs(&self) -> usize {
        self.inputs
    }

    /// Output channels `O`.
    pub fn outputs(&self) -> usize {
        self.bias.len()
    }

    /// f32s of scratch [`Winograd::run`] needs (any image size): the transformed patches and
    /// the products of one chunk of 32 blocks.
    pub fn scratch_len(&self) -> usize {
        POINTS * (self.inputs + self.outputs()) * CHUNK
    }

    /// [`Conv2d::run`] for a 3×3 stride-1 convolution: `out[o][y][x] = act(bias[o] +
    /// Σ_{c,i,j} weights[o][c][i][j] · x[c][y+i−1][x+j−1] (+ residual[o][y][x]))`, zeros
    /// outside the `h × w` image, for the output channels `outputs` (`out` holds
    /// `outputs.len()·h·w` values, `residual` all `O·h·w`). Any split of the output channels
    /// gives bit-identical values.
    #[allow(clippy::too_many_arguments)] // Conv2d::run's arguments
    pub fn run(
        &self,
        x: &[f32],
        (h, w): (usize, usize),
        residual: Option<&[f32]>,
        relu: bool,
        outputs: Range<usize>,
        out: &mut [f32],
        scratch: &mut [f32],
    ) -> Result<(), Error> {
        if h * w == 0 {
            return Err(Error::Dimensions("winograd image is empty"));
        }
        if outputs.start >= outputs.end || outputs.end > self.outputs() {
            return Err(Error::Dimensions("winograd output channels out of range"));
        }
        check_len("winograd input", x.len(), self.inputs * h * w)?;
        check_len("winograd output", out.len(), outputs.len() * h * w)?;
        check_len("winograd scratch", scratch.len(), self.scratch_len())?;
        if let Some(r) = residual {
            check_len("winograd residual", r.len(), self.outputs() * h * w)?;
        }
        rows_any(Job {
            conv: self,
            x,
            dims: (h, w),
            residual,
            relu,
            outputs,
            out,
            scratch,
        });
        Ok(())
    }
}

/// Transformed weights (see [`Winograd3d::pack`]) and biases of a 3×3×3 stride-1
/// convolution with zero padding 1 of a volume, the same contract as
/// [`Conv3d::run_levels`](crate::Conv3d::run_levels): the rows and columns by `F(4×4, 3×3)`,
/// the depth taps as `3·C` pseudo-channels. Each input level is transformed once for the
/// three output levels that read it (a ring of three levels).
#[derive(Debug, Clone, Copy)]
pub struct Winograd3d<'a> {
    packed: &'a [f32],
    bias: &'a [f32],
    inputs: usize,
}

impl<'a> Winograd3d<'a> {
    /// f32s [`Winograd3d::pack`] writes for `outputs` channels of `inputs` channels.
    pub const fn packed_len(inputs: usize, outputs: usize) -> usize {
        3 * Winograd::packed_len(3 * inputs, outputs)
    }

    /// Transforms `weights` (`[O][C][3][3][3]`, PyTorch's order) as [`Winograd::pack`] does
    /// each depth tap's 3×3 filter, three times: for an output level `l`, the ring slot
    /// `s = (l′ + 1) mod 3` of input level `l′` holds depth tap `(s − l) mod 3`, so rotation
    /// `l mod 3` orders the pseudo-channels `s·C + c` of that level's products.
    pub fn pack(weights: &[f32], inputs: usize, outputs: usize, packed: &mut [f32]) -> Result<(), Error> {
        if inputs == 0 || outputs == 0 {
            return Err(Error::Dimensions("winograd convolutions need channels"));
        }
        check_len("winograd3d weights", weights.len(), outputs * inputs * 27)?;
        check_len(
            "winograd3d packed weights",
            packed.len(),
            Self::packed_len(inputs, outputs),
        )?;
        for (rot, rotation) in packed
            .chunks_exact_mut(Winograd::packed_len(3 * inputs, outputs))
            .enumerate()
        {
            pack_points(rotation, 3 * inputs, outputs, |o, r| {
                let (slot, c) = (r / inputs, r % inputs);
                let at = ((o * inputs + c) * 3 + (slot + 3 - rot) % 3) * 9;
                weights.get(at..at + 9)
            });
        }
        Ok(())
    }

    /// A convolution from `inputs` channels to `bias.len()` over `packed` (as
    /// [`Winograd3d::pack`] wrote it); all finite.
    pub fn new(packed: &'a [f32], bias: &'a [f32], inputs: usize) -> Result<Self, Error> {
        check_weights(packed, bias, inputs, Self::packed_len(inputs, bias.len()))?;
        Ok(Winograd3d { packed, bias, inputs })
    }

    /// Input channels `C`.
    pub fn inputs(&self) -> usize {
        self.inputs
    }

    /// Output channels `O`.
    pub fn outputs(&self) -> usize {
        self.bias.len()
    }

    /// f32s of scratch [`Winograd3d::run_levels`] needs for `v`: three levels' transformed
    /// patches and one level's products for a chunk of 32 blocks, and the six input rows of
    /// each of its runs of blocks, widened.
    pub fn scratch_len(&self, v: &VolumeView<'_>) -> usize {
        let segments = (CHUNK / (v.w().div_ceil(4) + 2) + 2).min(MAX_SEGMENTS);
        POINTS * (3 * self.inputs + self.outputs()) * CHUNK + segments * 6 * v.w()
    }

    /// [`Conv3d::run_levels`](crate::Conv3d::run_levels) at stride 1: output channels
    /// `outputs` and levels `levels` of the convolution of `v` (or of `V ⊙ W` when `filter`
    /// is `W`), plus the bias, ReLU when `relu`; `out` holds `[outputs][levels][h][w]`. Any
    /// split of the channels or levels gives bit-identical values.
    pub fn run_levels(
        &self,
        v: &VolumeView<'_>,
        filter: Option<&[f32]>,
        relu: bool,
        (outputs, levels): (Range<usize>, Range<usize>),
        out: &mut [f32],
        scratch: &mut [f32],
    ) -> Result<(), Error> {
        let dims = (v.levels(), v.h(), v.w());
        let shape = (self.inputs, self.outputs(), dims, self.scratch_len(v));
        if let Some(job) = Job3d::checked(self, shape, v, filter, relu, (outputs, levels), out, scratch)? {
            rows_any(job);
        }
        Ok(())
    }
}

impl Rows for Job3d<'_, '_, Winograd3d<'_>> {
    /// For each chunk of 32 blocks: the levels' input transforms into a ring of three
    /// (`ring[(l′ + 1) mod 3][C][point][32]`, zeros for the padding levels −1 and `L`), and
    /// for each output level the products over its `3·C` pseudo-channels, then the output
    /// transform.
    #[inline(always)]
    fn rows<const CO: usize, const XT: usize>(self, tile: impl Fn(Tile<'_>, &mut [[f32; XT]; CO])) {
        let Job3d {
            conv,
            v,
            filter,
            relu,
            outputs,
            levels,
            out,
            scratch,
        } = self;
        let (c_in, h, w, cells) = (conv.inputs, v.h(), v.w(), v.cells());
        let level_len = c_in * POINTS * CHUNK;
        let (ring, rest) = scratch.split_at_mut(3 * level_len);
        let (m, lines) = rest.split_at_mut(POINTS * conv.outputs() * CHUNK);
        let per_rotation = Winograd::packed_len(3 * c_in, conv.outputs());
        let out_volume = levels.len() * cells;
        let mut work = Work::new();
        // Input level `l` (−1 ..= L) of block row `by`, chunk `b0`, into its ring slot.
        let mut transform = |l: usize, chunk: &Chunk, ring: &mut [f32], work: &mut Work| {
            // `l` is the level plus one (slot `l % 3`), so the padding level −1 is 0.
            let slot = &mut ring[(l % 3) * level_len..][..level_len];
            let Some(l) = l.checked_sub(1).filter(|&l| l < v.levels()) else {
                slot.fill(0.0);
                return;
            };
            for (c, patches) in slot.as_chunks_mut::<CHUNK>().0.chunks_exact_mut(POINTS).enumerate() {
                let at = |k: usize| chunk.segments[k].by;
                match (v.data(), filter) {
                    (VolumeData::F32(d), None) => {
                        let plane = &d[(c * v.levels() + l) * cells..][..cells];
                        input_transform(chunk, |k, i| patch_row(plane, (h, w), at(k), i), w, work, patches);
                    }
                    _ => {
                        // Each segment's rows widened (and filtered), then read as f32 ones are.
                        for (k, rows) in lines.chunks_exact_mut(6 * w).take(chunk.count).enumerate() {
                            for (i, line) in rows.chunks_exact_mut(w).enumerate() {
                                if let Some(y) = (4 * at(k) + i).checked_sub(1).filter(|&y| y < h) {
                                    v.row_f32(c, l * cells + y * w, filter, line);
                                }
                            }
                        }
                        let lines = &*lines;
                        let row = |k: usize, i: usize| {
                            (4 * at(k) + i)
                                .checked_sub(1)
                                .filter(|&y| y < h)
                                .and_then(|_| lines.get((6 * k + i) * w..(6 * k + i + 1) * w))
                        };
                        input_transform(chunk, row, w, work, patches);
                    }
                }
            }
        };
        for chunk in chunks((h, w)) {
            // Output level `ol` reads input levels ol − 1 ..= ol + 1 (indices + 1 below).
            transform(levels.start, &chunk, ring, &mut work);
            transform(levels.start + 1, &chunk, ring, &mut work);
            for ol in levels.clone() {
                transform(ol + 2, &chunk, ring, &mut work);
                let u = &conv.packed[(ol % 3) * per_rotation..][..per_rotation];
                multiply(u, conv.bias, 3 * c_in, ring, &outputs, chunk.lanes(), &tile, m);
                let at = (ol - levels.start) * cells;
                let dims = (&chunk, h, w);
                emit(
                    conv.bias,
                    &outputs,
                    m,
                    &mut work,
                    dims,
                    relu,
                    out,
                    |ob| ob * out_volume + at,
                    None,
                );
            }
        }
    }
}

/// The checks of [`Winograd::new`] and [`Winograd3d::new`]: channels, `packed.len() == len`,
/// every value finite.
fn check_weights(packed: &[f32], bias: &[f32], inputs: usize, len: usize) -> Result<(), Error> {
    if inputs == 0 || bias.is_empty() {
        return Err(Error::Dimensions("winograd convolutions need channels"));
    }
    check_len("winograd packed weights", packed.len(), len)?;
    if !packed.iter().chain(bias).all(|w| w.is_finite()) {
        return Err(Error::NonFinite("winograd weights"));
    }
    Ok(())
}

/// Writes `U = G g Gᵀ` of every point into `packed` (36 matrices, each laid out as
/// [`Conv2d::pack`] lays out a 1×1 convolution of `inputs` to `outputs` channels), `filter(o, c)`
/// being the 3×3 filter from input (or pseudo-input) `c` to output `o`; zeros past `outputs`.
fn pack_points<'w>(
    packed: &mut [f32],
    inputs: usize,
    outputs: usize,
    filter: impl Fn(usize, usize) -> Option<&'w [f32]>,
) {
    let per_point = Conv2d::packed_len(inputs, outputs, 1);
    for (xi, point) in packed.chunks_exact_mut(per_point).enumerate() {
        let (a, b) = (xi % 6, xi / 6); // point `xi`: row `xi % 6`, column `xi / 6`
        for (blk, block) in point.chunks_exact_mut(BLOCK * inputs).enumerate() {
            for (c, lanes) in block.chunks_exact_mut(BLOCK).enumerate() {
                for (j, p) in lanes.iter_mut().enumerate() {
                    let o = blk * BLOCK + j;
                    *p = match filter(o, c) {
                        Some(g) if o < outputs => transformed(g, a, b),
                        _ => 0.0,
                    };
                }
            }
        }
    }
}

/// `(G g Gᵀ)[a][b]` of one 3×3 filter `g`, in f64.
fn transformed(g: &[f32], a: usize, b: usize) -> f32 {
    let mut sum = 0.0f64;
    for i in 0..3 {
        for j in 0..3 {
            sum += G[a][i] * f64::from(g[i * 3 + j]) * G[b][j];
        }
    }
    sum as f32
}

/// `Bᵀ d` of six values: the input transform along one axis.
#[inline(always)]
fn bt(d: [f32; 6]) -> [f32; 6] {
    let [d0, d1, d2, d3, d4, d5] = d;
    [
        4.0 * d0 - 5.0 * d2 + d4,
        (d3 + d4) - 4.0 * (d1 + d2),
        (d4 - d3) + 4.0 * (d1 - d2),
        (d4 - d2) + 2.0 * (d3 - d1),
        (d4 - d2) - 2.0 * (d3 - d1),
        4.0 * d1 - 5.0 * d3 + d5,
    ]
}

/// `Aᵀ m` of six values: the output transform along one axis.
#[inline(always)]
fn at(m: [f32; 6]) -> [f32; 4] {
    let [m0, m1, m2, m3, m4, m5] = m;
    let (s12, d12, s34, d34) = (m1 + m2, m1 - m2, m3 + m4, m3 - m4);
    [m0 + s12 + s34, d12 + 2.0 * d34, s12 + 4.0 * s34, d12 + 8.0 * d34 + m5]
}

/// `f` on each of `CHUNK` lanes of six rows, into the `N` rows of `out` (one loop the
/// compiler vectorises across the lanes).
#[inline(always)]
fn lanes<const N: usize>(d: [&[f32; CHUNK]; 6], f: impl Fn([f32; 6]) -> [f32; N], out: &mut [[f32; CHUNK]; N]) {
    for t in 0..CHUNK {
        let y = f(core::array::from_fn(|k| d[k][t]));
        for (o, v) in out.iter_mut().zip(y) {
            o[t] = v;
        }
    }
}

/// The transforms' buffers, on the stack once a call (zeroing them per block row cost more
/// than the transforms).
struct Work {
    /// One input row's column quads around the chunk, split by column (see `input_transform`).
    quads: [[f32; CHUNK + 2]; 4],
    /// Row transforms of the patches' six rows: `rt[i][j]` is point `j` of row `i`.
    rt: [[[f32; CHUNK]; 6]; 6],
    /// The output transform along the columns: `half[i][b]` is column `b` of point row `i`.
    half: [[[f32; CHUNK]; 4]; 6],
    /// The outputs: `y[a]` is row `a` of the chunk's blocks (`4·32` columns).
    y: [[f32; 4 * CHUNK]; 4],
}

impl Work {
    fn new() -> Work {
        Work {
            quads: [[0.0; CHUNK + 2]; 4],
            rt: [[[0.0; CHUNK]; 6]; 6],
            half: [[[0.0; CHUNK]; 4]; 6],
            y: [[0.0; 4 * CHUNK]; 4],
        }
    }
}

impl Rows for Job<'_, Winograd<'_>> {
    /// Every row of 4×4 blocks, 32 blocks at a time: the input transform of each channel's
    /// patches into `V[C][point][32]`, the 36 products, then the output transform of each
    /// output channel.
    #[inline(always)]
    fn rows<const CO: usize, const XT: usize>(self, tile: impl Fn(Tile<'_>, &mut [[f32; XT]; CO])) {
        let Job {
            conv,
            x,
            dims: (h, w),
            residual,
            relu,
            outputs,
            out,
            scratch,
        } = self;
        let (c_in, plane) = (conv.inputs, h * w);
        let (v, m) = scratch.split_at_mut(POINTS * c_in * CHUNK);
        let (v, _) = v.as_chunks_mut::<CHUNK>();
        let mut work = Work::new();
        for chunk in chunks((h, w)) {
            for (c, patches) in v.chunks_exact_mut(POINTS).enumerate() {
                let plane = &x[c * plane..][..plane];
                let row = |k: usize, i| patch_row(plane, (h, w), chunk.segments[k].by, i);
                input_transform(&chunk, row, w, &mut work, patches);
            }
            multiply(
                conv.packed,
                conv.bias,
                c_in,
                v.as_flattened(),
                &outputs,
                chunk.lanes(),
                &tile,
                m,
            );
            let at = (&chunk, h, w);
            emit(
                conv.bias,
                &outputs,
                m,
                &mut work,
                at,
                relu,
                out,
                |ob| ob * plane,
                residual,
            );
        }
    }
}

/// Most runs of blocks one chunk holds: full block rows take their blocks and two lanes of
/// gap each.
const MAX_SEGMENTS: usize = CHUNK / 3 + 2;

/// A run of blocks in one block row of a chunk: blocks `b0..b0 + n` of block row `by` in
/// lanes `lane..lane + n`.
#[derive(Clone, Copy, Default)]
struct Segment {
    by: usize,
    b0: usize,
    n: usize,
    lane: usize,
}

/// The blocks of one chunk, in raster order across block rows: narrow planes would
/// otherwise leave most of each chunk's lanes (and its products' register tiles) empty. A
/// segment's transform reads two lanes past its blocks, so each is followed by two lanes of
/// gap whose values nobody reads.
#[derive(Clone, Copy)]
struct Chunk {
    segments: [Segment; MAX_SEGMENTS],
    count: usize,
}

impl Chunk {
    /// Its segments.
    fn segments(&self) -> &[Segment] {
        &self.segments[..self.count]
    }

    /// Lanes up to the end of the last segment (the products' columns).
    fn lanes(&self) -> usize {
        self.segments().last().map_or(0, |s| s.lane + s.n)
    }
}

/// The chunks of an `h × w` plane's 4×4 blocks.
fn chunks((h, w): (usize, usize)) -> impl Iterator<Item = Chunk> {
    let (rows, blocks) = (h.div_ceil(4), w.div_ceil(4));
    let (mut by, mut bx) = (0, 0);
    core::iter::from_fn(move || {
        if by >= rows {
            return None;
        }
        let mut chunk = Chunk {
            segments: [Segment::default(); MAX_SEGMENTS],
            count: 0,
        };
        let mut lane = 0;
        while lane < CHUNK && by < rows && chunk.count < MAX_SEGMENTS {
            let n = (blocks - bx).min(CHUNK - lane);
            chunk.segments[chunk.count] = Segment { by, b0: bx, n, lane };
            chunk.count += 1;
            lane += n + 2;
            bx += n;
            if bx == blocks {
                (by, bx) = (by + 1, 0);
            }
        }
        Some(chunk)
    })
}

/// The 36 products of a chunk: `M[point][band][32] = U[point]·V[point]` on the register tiles,
/// `U` packed as [`Winograd::pack`] writes it for `inputs` (pseudo-)channels, `v` the
/// transformed patches `[inputs][point][32]` (channel rows `36·32` apart).
#[allow(clippy::too_many_arguments)] // one call per chunk
#[inline(always)]
fn multiply<const CO: usize, const XT: usize>(
    packed: &[f32],
    bias: &[f32],
    inputs: usize,
    v: &[f32],
    outputs: &Range<usize>,
    n: usize,
    tile: &impl Fn(Tile<'_>, &mut [[f32; XT]; CO]),
    m: &mut [f32],
) {
    let per_point = Conv2d::packed_len(inputs, bias.len(), 1);
    let band = outputs.len();
    for point in 0..POINTS {
        let u = &packed[point * per_point..][..per_point];
        let products = &mut m[point * band * CHUNK..][..band * CHUNK];
        sweep(
            &Conv2d::unchecked(u, bias, inputs, 1),
            (&v[point * CHUNK..], POINTS * CHUNK, [0; 3]),
            outputs,
            n,
            tile,
            false,
            |oc, x0, sums, _| {
                // Whole tiles (the columns past `n` are never read): a fixed-size copy.
                if let Some(dst) = products[(oc - outputs.start) * CHUNK + x0..].first_chunk_mut::<XT>() {
                    *dst = *sums;
                }
            },
        );
    }
}

/// The output transform of each channel of `outputs` from the products `m` of `chunk`, plus
/// its bias (and `residual[oc]`'s value), ReLU when `relu`, into the band's `h × w` plane at
/// `out[plane(ob)..]` (`ob` the channel's index in the band).
#[allow(clippy::too_many_arguments)] // one call per chunk
#[inline(always)]
fn emit(
    bias: &[f32],
    outputs: &Range<usize>,
    m: &[f32],
    work: &mut Work,
    (chunk, h, w): (&Chunk, usize, usize),
    relu: bool,
    out: &mut [f32],
    plane: impl Fn(usize) -> usize,
    residual: Option<&[f32]>,
) {
    let band = outputs.len();
    let (m, _) = m.as_chunks::<CHUNK>();
    for oc in outputs.clone() {
        let ob = oc - outputs.start;
        output_transform(|p| m.get(p * band + ob).unwrap_or(&ZERO), work);
        let b = bias[oc];
        for seg in chunk.segments() {
            let (x0, cols) = (4 * seg.b0, (4 * seg.n).min(w - 4 * seg.b0));
            for a in 0..4.min(h - 4 * seg.by) {
                let at = (4 * seg.by + a) * w + x0;
                let dst = &mut out[plane(ob) + at..][..cols];
                let act = |s: f32| if relu { s.max(0.0) } else { s };
                let y = &work.y[a][4 * seg.lane..];
                match residual.map(|r| &r[oc * h * w + at..][..cols]) {
                    Some(r) => {
                        for ((d, &s), &r) in dst.iter_mut().zip(y).zip(r) {
                            *d = act(s + b + r);
                        }
                    }
                    None => {
                        for (d, &s) in dst.iter_mut().zip(y) {
                            *d = act(s + b);
                        }
                    }
                }
            }
        }
    }
}

/// Zeros in place of a missing row (never used: every row exists).
const ZERO: [f32; CHUNK] = [0.0; CHUNK];

/// Input row `i` of block row `by`'s patches in an `h × w` plane: row `4·by + i − 1`, `None`
/// for the zero padding.
#[inline(always)]
fn patch_row(plane: &[f32], (h, w): (usize, usize), by: usize, i: usize) -> Option<&[f32]> {
    (4 * by + i)
        .checked_sub(1)
        .filter(|&y| y < h)
        .and_then(|y| plane.get(y * w..(y + 1) * w))
}

/// `Bᵀ d B` of the patches of `chunk`'s blocks in one channel, input row `i` of segment `s`
/// being `row(s, i)` (`w` wide; `None`: zero padding), into `patches[p]` for point `p` (row
/// `p % 6`, column `p / 6`).
#[inline(always)]
fn input_transform<'x>(
    chunk: &Chunk,
    row: impl Fn(usize, usize) -> Option<&'x [f32]>,
    w: usize,
    work: &mut Work,
    patches: &mut [[f32; CHUNK]],
) {
    let Work { quads, rt, .. } = work;
    for (i, r) in rt.iter_mut().enumerate() {
        for (k, seg) in chunk.segments().iter().enumerate() {
            fill_quads(quads, row(k, i).and_then(|s| s.get(..w)), w, seg);
        }
        let at = |k: usize, from: usize| quads[k][from..].first_chunk::<CHUNK>().unwrap_or(&ZERO);
        lanes([at(3, 0), at(0, 1), at(1, 1), at(2, 1), at(3, 1), at(0, 2)], bt, r);
    }
    for (j, col) in patches.as_chunks_mut::<6>().0.iter_mut().enumerate() {
        lanes(core::array::from_fn(|i| &rt[i][j]), bt, col);
    }
}

/// `quads[k][lane + s]` for `s` in `0..n + 2`: column `k` of the row's column quad
/// `b0 − 1 + s` (zeros outside the row, all zeros for a padding row), read straight from the
/// image (a copied line first stalled every load on store forwarding). A patch's columns
/// `4t − 1 .. 4t + 4` (block `b0 + t`) are then `quads[3][t]`, `quads[0..4][t + 1]` and
/// `quads[0][t + 2]` (from `lane`).
#[inline(always)]
fn fill_quads(quads: &mut [[f32; CHUNK + 2]; 4], src: Option<&[f32]>, w: usize, seg: &Segment) {
    let Segment { b0, n, lane, .. } = *seg;
    let span = lane..lane + n + 2;
    let Some(src) = src else {
        for q in quads.iter_mut() {
            q[span.clone()].fill(0.0);
        }
        return;
    };
    let lo = usize::from(b0 == 0); // quad −1 is padding
    let hi = (w / 4 + 1).saturating_sub(b0).clamp(lo, n + 2); // whole quads end here
    for q in quads.iter_mut() {
        q[lane..lane + lo].fill(0.0);
    }
    let whole = &src[4 * (b0 + lo - 1)..4 * (b0 + hi - 1)];
    for (s, quad) in (lane + lo..lane + hi).zip(whole.as_chunks::<4>().0) {
        for (q, &v) in quads.iter_mut().zip(quad) {
            q[s] = v;
        }
    }
    for s in hi..n + 2 {
        for (k, q) in quads.iter_mut().enumerate() {
            q[lane + s] = src.get(4 * (b0 + s - 1) + k).copied().unwrap_or(0.0);
        }
    }
}

/// `Aᵀ M A` of one output channel's products (`m(p)` the 32 blocks' values of point `p`)
/// into `work.y`.
#[inline(always)]
fn output_transform<'m>(m: impl Fn(usize) -> &'m [f32; CHUNK], work: &mut Work) {
    for (i, r) in work.half.iter_mut().enumerate() {
        lanes(core::array::from_fn(|j| m(6 * j + i)), at, r);
    }
    // Then along the rows, each block's four columns written side by side.
    let Work { half, y, .. } = work;
    for t in 0..CHUNK {
        for b in 0..4 {
            let ys = at(core::array::from_fn(|i| half[i][b][t]));
            for (row, v) in y.iter_mut().zip(ys) {
                row[4 * t + b] = v;
            }
        }
    }
}

/// The portable tiles' result, for the tests (the dispatched copies must give its bits).
#[cfg(test)]
#[allow(clippy::too_many_arguments)]
fn run_portable(
    conv: &Winograd<'_>,
    x: &[f32],
    dims: (usize, usize),
    residual: Option<&[f32]>,
    relu: bool,
    outputs: Range<usize>,
    out: &mut [f32],
    scratch: &mut [f32],
) {
    Job {
        conv,
        x,
        dims,
        residual,
        relu,
        outputs,
        out,
        scratch,
    }
    .rows::<4, 16>(portable);
}

#[cfg(test)]
mod tests;
