//! The pipeline's public types: its options and limits, a frame's input, output and timings.

use crate::alloc::Retainer;
use crate::precision::Precision;
use std::fmt;

use std::time::{Duration, Instant};

/// A rectified RGB image, 8 bits per channel, interleaved, row-major.
#[derive(Debug, Clone, Copy)]
pub struct Image<'a> {
    /// Columns.
    pub width: usize,
    /// Rows.
    pub height: usize,
    /// `width·height·3` bytes.
    pub rgb: &'a [u8],
}

impl<'a> Image<'a> {
    /// An image of `width × height` RGB8 pixels (checked when a frame runs).
    pub fn new(width: usize, height: usize, rgb: &'a [u8]) -> Self {
        Image { width, height, rgb }
    }
}

/// Runtime options.
#[derive(Debug, Clone)]
pub struct Options {
    /// How the pipeline uses memory.
    pub memory: MemoryPolicy,
    /// Keep every step's disparity in the output.
    pub keep_steps: bool,
    /// Graph precision.
    pub precision: Precision,
    /// Threads for tract's matrix products (1: the calling thread only).
    pub threads: usize,
    /// Leave every layer of the aggregator graphs in tract: a trailing one-channel 3×3×3
    /// convolution is otherwise run by `dv_kernels::cost_head`, a 1×1×1 convolution of the volume by
    /// `dv_kernels::pointwise` and a stride-2 3×3×3 one (with the stride-1 ones behind it) by
    /// `dv_kernels::conv3d` (same result within f32 rounding; for comparisons).
    pub layers_in_graph: bool,
}

/// How the pipeline uses memory between and within frames: the one place its memory choices
/// live (DESIGN.md §2), set by whoever owns the process's allocator — the `dv` binary from
/// its flags. The defaults suit a library user without a [`RetainLarge`] allocator.
///
/// [`RetainLarge`]: crate::alloc::RetainLarge
#[derive(Clone, Copy)]
pub struct MemoryPolicy {
    /// Refuse frames whose estimated working memory exceeds this many MB.
    pub limit_mb: usize,
    /// Keep peak RSS near the live heap: [`Pipeline::new`] has the C heap map blocks of 2 MB
    /// and more straight from the OS ([`crate::alloc::map_large_blocks`], process-wide) and
    /// each graph run starts by handing free heap pages back ([`crate::alloc::trim_heap`]).
    /// glibc otherwise keeps earlier runs' freed tensors resident and the next run's peak
    /// stacks on them (640×480, 1 thread: 127 instead of 163 MB, frames within a few %). No
    /// effect where the C library has neither call (musl: the static builds).
    pub lean_heap: bool,
    /// Freed large blocks the allocator keeps for the next pass's identical tensors.
    pub retain: Retain,
    /// Fresh blocks of 2 MB and more ask the kernel for transparent huge pages
    /// ([`RetainLarge::set_huge_pages`]): most of a frame's page faults saved. Leave it off
    /// over an allocator that keeps freed ranges mapped for reuse (mimalloc) or with the kept
    /// heap (`lean_heap: false`, glibc then serves large blocks from a heap it reuses).
    ///
    /// [`RetainLarge::set_huge_pages`]: crate::alloc::RetainLarge::set_huge_pages
    pub huge_pages: bool,
    /// The process's global allocator when it is a [`RetainLarge`]: `retain` and `huge_pages`
    /// act on it (without one they do nothing).
    ///
    /// [`RetainLarge`]: crate::alloc::RetainLarge
    pub allocator: Option<&'static dyn Retainer>,
}

/// How many freed large blocks the allocator keeps ([`MemoryPolicy::retain`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Retain {
    /// At most this many bytes (0: none).
    Bytes(usize),
    /// For each frame, as many bytes as keep its estimated peak under `peak` bytes
    /// ([`Pipeline::retain_budget`](crate::Pipeline::retain_budget)).
    Auto {
        /// The process's peak to stay under, in bytes.
        peak: usize,
    },
}

impl Default for MemoryPolicy {
    fn default() -> Self {
        MemoryPolicy {
            limit_mb: 1024,
            lean_heap: true,
            retain: Retain::Bytes(0),
            huge_pages: false,
            allocator: None,
        }
    }
}

impl fmt::Debug for MemoryPolicy {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("MemoryPolicy")
            .field("limit_mb", &self.limit_mb)
            .field("lean_heap", &self.lean_heap)
            .field("retain", &self.retain)
            .field("huge_pages", &self.huge_pages)
            .field("allocator", &self.allocator.map(|_| "RetainLarge"))
            .finish()
    }
}

/// The C heap's mmap threshold under [`MemoryPolicy::lean_heap`]: fixed, so glibc stops raising
/// it (and its trim threshold with it) after large frees, and low, so tract's per-run tensors
/// of a few MB (at 640×480 its 8.4 MB `Pad` outputs) are mapped and unmapped whole instead
/// of fragmenting the heap (640×480, peak RSS on one / two threads: 32 MB gave 147–167 /
/// 161–166 MB, 4 MB 122 / 123 MB, frames alike). 2 MB rather than 4 so that the encoder's
/// 2–4 MB tensors are mapped on their own and get huge pages (`alloc::HUGE_BLOCK`): the
/// encoder 33 against 42 ms on one thread, peak RSS 6 MB lower (dv-cli/README.md,
/// "Allocator").
pub(super) const LEAN_HEAP_MMAP_BYTES: usize = 2 << 20;

// Blocks marked for huge pages must be mapped on their own (`alloc::HUGE_BLOCK`).
const _: () = assert!(LEAN_HEAP_MMAP_BYTES <= crate::alloc::HUGE_BLOCK);

/// Most threads accepted by [`Options::threads`].
pub const MAX_THREADS: usize = 256;

impl Default for Options {
    fn default() -> Self {
        Options {
            memory: MemoryPolicy::default(),
            keep_steps: false,
            precision: Precision::F32,
            threads: 1,
            layers_in_graph: false,
        }
    }
}

/// How far a frame's DDIM schedule may run (anytime inference, DESIGN §1.7).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Limit {
    /// Every step of the configuration.
    #[default]
    Full,
    /// At most this many steps (0: the base pass alone): a deadline's deterministic twin.
    Steps(usize),
    /// As many steps as fit in this time since the frame started (planning excluded); the
    /// base pass always runs, and a frame is late by at most one step's time.
    Deadline(Duration),
}

/// [`Limit::Deadline`] as a sampler budget: another step while the time so far plus the
/// longest pass-to-pass interval of the frame fits.
pub(super) struct DeadlineBudget {
    pub(super) limit: Duration,
    /// The frame's start, planning excluded (the deadline's zero).
    pub(super) start: Instant,
    /// The sampler's start, then the last question.
    pub(super) last: Instant,
    pub(super) longest: Duration,
}

impl dv_core::Budget for DeadlineBudget {
    fn another(&mut self, _done: usize) -> bool {
        let now = Instant::now();
        self.longest = self.longest.max(now - self.last);
        self.last = now;
        now - self.start + self.longest <= self.limit
    }
}

/// Wall time of each stage of the last frame.
#[derive(Debug, Clone, Default)]
pub struct Timings {
    /// Planning (only on the first frame of a size).
    pub plan: Duration,
    /// Padding and normalisation.
    pub prepare: Duration,
    /// Encoder graph.
    pub encoder: Duration,
    /// The encoder's layers run in `dv_kernels::conv2d` (part of `encoder`; all of them for the
    /// reference encoder).
    pub encoder_convs: Duration,
    /// Cost-volume construction (dv-core).
    pub volume: Duration,
    /// Base aggregator graph.
    pub base: Duration,
    /// Each filtered aggregator graph run.
    pub passes: Vec<Duration>,
    /// All fused regressions of the frame (dv-core, on `threads` threads).
    pub regress: Duration,
    /// All aggregator heads run in `dv_kernels::cost_head`, with the peeled tops around them
    /// (`dv_kernels::AggregatorTop`: the interleave, skip and ReLUs, and the phase convolutions
    /// made level by level inside it); part of `base` and `passes`.
    pub head: Duration,
    /// All aggregator skip convolutions run in `dv_kernels::pointwise` (part of `base` and
    /// `passes`).
    pub pointwise: Duration,
    /// All aggregator first strided convolutions, and the stride-1 ones peeled with them, run
    /// in `dv_kernels::conv3d` (part of `base` and `passes`).
    pub down: Duration,
    /// All aggregator 3×3×3 convolutions before the peeled phase convolutions, run in
    /// `dv_kernels::Winograd3d` (part of `base` and `passes`; not in `head`). The phase
    /// convolutions themselves (`dv_kernels::PhaseConv`) run level by level inside the top, so
    /// their time is in `head`.
    pub phases: Duration,
    /// The whole sampler (graph runs included).
    pub sampler: Duration,
    /// The whole frame.
    pub total: Duration,
}

impl Timings {
    /// Time outside graph runs (the filter, regression, DDIM, renewal, conversions).
    pub fn outside_graphs(&self) -> Duration {
        let graphs = self.encoder + self.base + self.passes.iter().sum::<Duration>();
        self.total.saturating_sub(graphs + self.plan)
    }

    /// The sampler's time outside its graph runs (filter, regression, DDIM, renewal, noise).
    pub fn sampler_outside(&self) -> Duration {
        let graphs = self.base + self.passes.iter().sum::<Duration>();
        self.sampler.saturating_sub(graphs)
    }
}

/// The result of one frame, cropped to the input size.
#[derive(Debug, Clone)]
pub struct Output {
    /// Columns.
    pub width: usize,
    /// Rows.
    pub height: usize,
    /// Disparity (pixels), row-major.
    pub disparity: Vec<f32>,
    /// The last step's uncertainty (pixels).
    pub uncertainty: Vec<f32>,
    /// The base network's disparity, when the frame computed it at every pixel: always for
    /// [`Pipeline::run_base`] and with [`Options::keep_steps`], else only for a configuration
    /// that integrates it (others read it at the cell centres alone, a quarter of the work).
    pub base: Option<Vec<f32>>,
    /// Every DDIM step's record, when [`Options::keep_steps`] is set.
    pub steps: Vec<Step>,
    /// DDIM steps run: the configuration's, or fewer when a [`Limit`] cut the frame short
    /// (0 for [`Pipeline::run_base`]).
    pub steps_done: usize,
    /// Stage timings.
    pub timings: Timings,
}

/// One DDIM step of a frame (kept with [`Options::keep_steps`]).
#[derive(Debug, Clone)]
pub struct Step {
    /// The step's time `t`.
    pub t: usize,
    /// The next time (`-1` on the last step).
    pub t_next: i32,
    /// The step's disparity (input size).
    pub disparity: Vec<f32>,
    /// The step's uncertainty (input size).
    pub uncertainty: Vec<f32>,
    /// The step's filter `W`, `[L][h][w]` on the padded 1/4-resolution grid.
    pub filter: Vec<f32>,
    /// The grid of `filter`: `(h, w)` cells (the padded input over 4).
    pub grid: (usize, usize),
    /// Mean over cells of the filter's entropy in nats ([`dv_core::filter::mean_entropy`]).
    pub entropy: f32,
}
