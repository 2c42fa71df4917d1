//! Work split across threads in bands (of output channels, levels, rows or noise draws), each
//! band's result bit-identical to one band's.

use crate::error::{Error, Result};
use dv_core::{NoiseSource, Pcg32};
use tract_nnef::prelude::Tensor;

/// `f(units, band, scratch)` over `out` split into bands of whole units (`unit` values each:
/// output channels, cost levels or volume channels), one band per thread (`threads`), each with its own
/// `scratch` f32s. The scratch is allocated here, in the calling thread: band threads that
/// allocate get allocator arenas of their own, whose freed memory stays resident.
pub(crate) fn in_bands<T: Send, F>(
    threads: usize,
    out: &mut [T],
    unit: usize,
    scratch: usize,
    f: F,
) -> std::result::Result<(), dv_core::Error>
where
    F: Fn(std::ops::Range<usize>, &mut [T], &mut [f32]) -> std::result::Result<(), dv_core::Error> + Sync,
{
    in_weighted_bands(threads, out, unit, scratch, |_| 1, f)
}

/// [`in_bands`] with bands of about equal total `work(unit index)` instead of equal unit
/// counts (a volume's correlation channels cost several times its concatenation ones).
pub(crate) fn in_weighted_bands<T: Send, F>(
    threads: usize,
    out: &mut [T],
    unit: usize,
    scratch: usize,
    work: impl Fn(usize) -> usize,
    f: F,
) -> std::result::Result<(), dv_core::Error>
where
    F: Fn(std::ops::Range<usize>, &mut [T], &mut [f32]) -> std::result::Result<(), dv_core::Error> + Sync,
{
    let units = out.len().checked_div(unit).unwrap_or(0);
    let bands = threads.clamp(1, units.max(1));
    if bands == 1 || units * unit != out.len() {
        // One band (or a length that is not whole units, which `f` reports).
        return f(0..units, out, &mut vec![0.0f32; scratch]);
    }
    let ranges = balanced_ranges(units, bands, work);
    let mut scratch_all = vec![0.0f32; scratch.max(1) * ranges.len()];
    std::thread::scope(|s| {
        let f = &f;
        let mut rest = out;
        let mut jobs = Vec::with_capacity(ranges.len());
        for (range, sc) in ranges.into_iter().zip(scratch_all.chunks_mut(scratch.max(1))) {
            let (band, tail) = std::mem::take(&mut rest).split_at_mut(range.len() * unit);
            rest = tail;
            jobs.push(s.spawn(move || f(range, band, &mut sc[..scratch])));
        }
        join_bands(jobs).map(drop)
    })
}

/// `0..units` cut into at most `bands` non-empty contiguous ranges of about equal total
/// `work`: a unit joins the current range while its midpoint in the running total is at or
/// below the range's share, so equal work gives ranges of `units / bands` give or take one.
pub(crate) fn balanced_ranges(
    units: usize,
    bands: usize,
    work: impl Fn(usize) -> usize,
) -> Vec<std::ops::Range<usize>> {
    let total: usize = (0..units).map(&work).sum();
    let mut ranges = Vec::with_capacity(bands);
    let (mut start, mut done) = (0, 0);
    for u in 0..units {
        let w = work(u);
        let share = total * (ranges.len() + 1);
        // `done + w/2 > total·(k+1)/bands`, in integers.
        if u > start && ranges.len() + 1 < bands && (2 * done + w) * bands > 2 * share {
            ranges.push(start..u);
            start = u;
        }
        done += w;
    }
    ranges.push(start..units);
    ranges
}

/// A peeled layer's output: an f32 tensor of `shape` filled by `fill`.
pub(crate) fn tensor_of(shape: &[usize], fill: impl FnOnce(&mut [f32]) -> Result<()>) -> Result<Tensor> {
    let bad = |e| Error::Input(format!("a peeled layer's output: {e}"));
    let mut t = Tensor::zero::<f32>(shape).map_err(bad)?;
    {
        let mut view = t.try_as_plain_ram_mut().map_err(bad)?;
        fill(view.as_slice_mut::<f32>().map_err(bad)?)?;
    }
    Ok(t)
}

/// The seeded noise of [`crate::Pipeline::run`]: a [`Pcg32`] whose large fills run in one band per
/// thread, each band's generator advanced to its own first draw ([`Pcg32::advance`]). The
/// values are those of one fill, bit for bit, whatever the thread count; a frame's five
/// full-volume draws (~2.4 ms each at 640×480) are otherwise serial work outside the graphs.
pub(crate) struct BandedNoise {
    rng: Pcg32,
    threads: usize,
}

/// Values below which a fill stays on the calling thread (a thread costs ~tens of µs).
pub(crate) const NOISE_BAND_MIN: usize = 1 << 16;

impl BandedNoise {
    /// [`Pcg32::new`]`(seed)` banded over `threads`.
    pub(crate) fn new(seed: u64, threads: usize) -> Self {
        BandedNoise {
            rng: Pcg32::new(seed),
            threads,
        }
    }

    /// `fill(generator, band)` over `out` in bands starting at multiples of `align` values,
    /// band `i`'s generator advanced by its offset (one draw per value before it); then the
    /// generator moves past the `draws` the whole fill took.
    fn banded(
        &mut self,
        out: &mut [f32],
        align: usize,
        draws: u64,
        fill: impl Fn(&mut Pcg32, &mut [f32]) -> std::result::Result<(), dv_core::Error> + Sync,
    ) -> std::result::Result<(), dv_core::Error> {
        let bands = self.threads.clamp(1, out.len().div_ceil(NOISE_BAND_MIN).max(1));
        if bands == 1 {
            return fill(&mut self.rng, out);
        }
        let per = out.len().div_ceil(bands).next_multiple_of(align);
        let rng = &self.rng;
        let fill = &fill;
        std::thread::scope(|s| {
            let jobs: Vec<_> = out
                .chunks_mut(per)
                .enumerate()
                .map(|(i, band)| {
                    let mut g = rng.clone();
                    g.advance((i * per) as u64);
                    s.spawn(move || fill(&mut g, band))
                })
                .collect();
            join_bands(jobs).map(drop)
        })?;
        self.rng.advance(draws);
        Ok(())
    }
}

impl NoiseSource for BandedNoise {
    fn fill_gaussian(&mut self, out: &mut [f32]) -> std::result::Result<(), dv_core::Error> {
        // Values 2p and 2p + 1 come from draws 2p and 2p + 1: bands start at even offsets.
        let draws = Pcg32::gaussian_draws(out.len());
        self.banded(out, 2, draws, |g, band| g.fill_gaussian(band))
    }

    fn fill_uniform(&mut self, out: &mut [f32]) -> std::result::Result<(), dv_core::Error> {
        let draws = out.len() as u64;
        self.banded(out, 1, draws, |g, band| g.fill_uniform(band))
    }
}

/// Waits for every band of a `dv-core` kernel split across threads and returns their results
/// in order; the first error wins. A panic in a band is a bug in dv-core: it is passed on
/// rather than hidden.
pub(crate) fn join_bands<T>(
    jobs: Vec<std::thread::ScopedJoinHandle<'_, std::result::Result<T, dv_core::Error>>>,
) -> std::result::Result<Vec<T>, dv_core::Error> {
    jobs.into_iter()
        .map(|j| j.join().unwrap_or_else(|p| std::panic::resume_unwind(p)))
        .collect()
}

/// A tensor of `shape` (`[1, O, …]`) computed by `f` in bands of its `O` channels over `threads`, `f`
/// given `scratch` f32s.
pub(crate) fn channel_bands<F>(threads: usize, shape: &[usize], scratch: usize, f: F) -> Result<Tensor>
where
    F: Fn(std::ops::Range<usize>, &mut [f32], &mut [f32]) -> std::result::Result<(), dv_core::Error> + Sync,
{
    tensor_of(shape, |out| {
        let per_output = out.len() / shape.get(1).copied().unwrap_or(1).max(1);
        Ok(in_bands(threads, out, per_output, scratch, f)?)
    })
}

/// A peeled 3-D convolution's output of `shape` (`[1, O, L', h', w']`) computed by `f` in
/// bands of its output levels, one per thread, `f` given `scratch` f32s: a band reads only
/// the input levels under it, where bands of output channels would each widen and filter
/// the whole input volume. Bit-identical to one band (`dv_kernels::Conv3d::run_levels`).
pub(crate) fn level_bands<F>(threads: usize, shape: &[usize], scratch: usize, f: F) -> Result<Tensor>
where
    F: Fn(std::ops::Range<usize>, &mut [f32], &mut [f32]) -> std::result::Result<(), dv_core::Error> + Sync,
{
    tensor_of(shape, |out| level_bands_into(threads, shape, scratch, out, f))
}

/// [`level_bands`] into `out` (`shape`'s length; every value is written).
pub(crate) fn level_bands_into<F>(threads: usize, shape: &[usize], scratch: usize, out: &mut [f32], f: F) -> Result<()>
where
    F: Fn(std::ops::Range<usize>, &mut [f32], &mut [f32]) -> std::result::Result<(), dv_core::Error> + Sync,
{
    let &[_, o, lo, ho, wo] = shape else {
        return Err(dv_core::Error::Dimensions("a peeled 3-D layer's output is 5-D").into());
    };
    let plane = ho * wo;
    let bands = threads.clamp(1, lo.max(1));
    if bands == 1 {
        return Ok(f(0..lo, out, &mut vec![0.0; scratch])?);
    }
    let per = lo.div_ceil(bands);
    let ranges: Vec<_> = (0..lo).step_by(per).map(|l| l..(l + per).min(lo)).collect();
    let parts = std::thread::scope(|s| {
        let f = &f;
        let jobs: Vec<_> = ranges
            .iter()
            .map(|r| {
                let r = r.clone();
                s.spawn(move || {
                    let mut part = vec![0.0f32; o * r.len() * plane];
                    f(r, &mut part, &mut vec![0.0; scratch]).map(|()| part)
                })
            })
            .collect();
        join_bands(jobs)
    })?;
    // Each band holds `[O][its levels][h'][w']`: lay its channels back in place.
    for (r, part) in ranges.iter().zip(&parts) {
        let n = r.len() * plane;
        for (oc, src) in part.chunks_exact(n).enumerate() {
            out[(oc * lo + r.start) * plane..][..n].copy_from_slice(src);
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use dv_core::volume::{build_channels, Features};
    use half::f16;

    #[test]
    fn balanced_ranges_cover_every_unit_once_and_share_the_work() {
        // The reference volume: 8 correlation channels of work 5, 8 concatenation ones of 1.
        let recipe = dv_core::volume::Recipe {
            groups: 8,
            gwc_features: 32,
            cat_features: 4,
        };
        let work = |c| recipe.channel_work(c);
        let one = balanced_ranges(16, 1, work);
        assert_eq!((one.len(), one.first().cloned()), (1, Some(0..16)));
        // Work 25 / 23 on two bands, 10 / 15 / 10 / 13 on four.
        assert_eq!(balanced_ranges(16, 2, work), [0..5, 5..16]);
        assert_eq!(balanced_ranges(16, 4, work), [0..2, 2..5, 5..7, 7..16]);
        // Equal work: equal counts, give or take one.
        assert_eq!(balanced_ranges(16, 2, |_| 1), [0..8, 8..16]);
        assert_eq!(balanced_ranges(7, 3, |_| 1), [0..2, 2..5, 5..7]);
        for (units, bands) in [(1, 4), (3, 8), (48, 3), (16, 16), (5, 2)] {
            let r = balanced_ranges(units, bands, |u| 1 + u % 3);
            assert!(
                r.len() <= bands && r.iter().all(|r| !r.is_empty()),
                "{units} {bands}: {r:?}"
            );
            assert_eq!(r.first().map(|r| r.start), Some(0));
            assert_eq!(r.last().map(|r| r.end), Some(units));
            assert!(r.windows(2).all(|p| p[0].end == p[1].start), "{r:?}");
        }
    }

    #[test]
    fn weighted_bands_build_the_same_volume_as_one_band() {
        let recipe = dv_core::volume::Recipe {
            groups: 2,
            gwc_features: 8,
            cat_features: 1,
        };
        let (h, w, levels) = (3, 7, 4);
        let plane = h * w;
        let ramp = |n: usize, k: f32| (0..n).map(|i| (i as f32 * k).sin() * 3.0).collect::<Vec<_>>();
        let (gl, gr) = (ramp(8 * plane, 0.37), ramp(8 * plane, 0.91));
        let (cl, cr) = (ramp(plane, 1.3), ramp(plane, 0.55));
        let feats = Features {
            gwc_left: &gl,
            gwc_right: &gr,
            cat_left: &cl,
            cat_right: &cr,
            h,
            w,
        };
        let len = recipe.channels() * levels * plane;
        let mut want = vec![f16::ZERO; len];
        build_channels(&recipe, &feats, levels, 0..recipe.channels(), &mut want).unwrap();
        for threads in 1..=5 {
            let mut got = vec![f16::from_f32(9.0); len];
            in_weighted_bands(
                threads,
                &mut got,
                levels * plane,
                0,
                |c| recipe.channel_work(c),
                |ch, part, _| build_channels(&recipe, &feats, levels, ch, part),
            )
            .unwrap();
            assert!(
                got.iter().zip(&want).all(|(a, b)| a.to_bits() == b.to_bits()),
                "{threads} threads"
            );
        }
    }

    #[test]
    fn banded_noise_gives_one_fills_values_on_any_thread_count() {
        // Large and odd lengths, both kinds interleaved: the same values and the same state
        // after as the plain generator's.
        let lens = [300_001, 5, 2 * NOISE_BAND_MIN + 2, 70_000];
        let mut want = Vec::new();
        let mut plain = Pcg32::new(3);
        for (i, &n) in lens.iter().enumerate() {
            let mut v = vec![0.0f32; n];
            if i % 2 == 0 {
                plain.fill_gaussian(&mut v).unwrap();
            } else {
                plain.fill_uniform(&mut v).unwrap();
            }
            want.push(v);
        }
        let next = plain.next_u32();
        for threads in 1..=4 {
            let mut noise = BandedNoise {
                rng: Pcg32::new(3),
                threads,
            };
            for (i, (&n, w)) in lens.iter().zip(&want).enumerate() {
                let mut v = vec![0.0f32; n];
                if i % 2 == 0 {
                    noise.fill_gaussian(&mut v).unwrap();
                } else {
                    noise.fill_uniform(&mut v).unwrap();
                }
                assert!(v == *w, "{threads} threads, fill {i}");
            }
            assert_eq!(noise.rng.next_u32(), next, "{threads} threads: the state after");
        }
    }
}
