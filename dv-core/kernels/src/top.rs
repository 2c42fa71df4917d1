//! The aggregator's top, fused: the last ×2 upsampling's eight parity phases interleaved to
//! full resolution, plus the skip connection (a 1×1×1 convolution of the volume or of
//! `V ⊙ W`, Eq. 9, then ReLU), ReLU, and the head — `head(relu(up(P) + relu(skip(V))))` —
//! without building its input: a ring of three full-resolution levels is all it keeps.
//!
//! Why it lives here rather than in the graph: tract interleaves the phases with three
//! transposes of the full-resolution feature volume (~60 ms a pass at 640×480, each a 29.5 MB
//! copy), adds the skip input (another 29.5 MB tensor, alive the whole run) and applies ReLU
//! over it; here each level is made once, row by row, straight from the phases and the
//! stored (f16) volume. `dv-tract` peels this tail off a graph at plan time when it finds it
//! (the graph then ends at the phases) and runs it here.
//!
//! The phases `P` are `[8·C][L/2][h/2][w/2]`, channel `8c + 4·pd + 2·ph + pw` holding the
//! full-resolution voxels `(2l + pd, 2y + ph, 2x + pw)` of feature channel `c`.
//!
//! ```
//! use dv_kernels::top::AggregatorTop;
//! use dv_kernels::{CostHead, Pointwise};
//! use dv_core::{VolumeData, VolumeView};
//! // One volume channel, one feature channel; the skip is zero, the head copies its input.
//! let skip = Pointwise::new(&[0.0], &[0.0])?;
//! let mut taps = [0.0f32; 27];
//! taps[13] = 1.0;
//! let top = AggregatorTop::new(skip, CostHead::new(&taps, 0.0)?)?;
//! let volume = [0.0f32; 2 * 2 * 2];
//! let v = VolumeView::new(VolumeData::F32(&volume), 1, 2, 2, 2)?;
//! let phases: Vec<f32> = (0..8).map(|p| p as f32 - 3.0).collect(); // one voxel per phase
//! let mut cost = [0.0f32; 8];
//! let mut scratch = vec![0.0f32; AggregatorTop::scratch_len(&v, 1)];
//! top.run(&phases, &v, None, 0..2, &mut cost, &mut scratch)?;
//! assert_eq!(cost, [0.0, 0.0, 0.0, 0.0, 1.0, 2.0, 3.0, 4.0]); // ReLU of P, interleaved
//! # Ok::<(), dv_core::Error>(())
//! ```

use crate::cost_head::CostHead;
use crate::pointwise::{mix_row, Pointwise};
use core::ops::Range;
use dv_core::error::{check_len, Error};
use dv_core::volume::VolumeView;

/// The skip connection and head of an aggregator's top.
#[derive(Debug, Clone, Copy)]
pub struct AggregatorTop<'a> {
    skip: Pointwise<'a>,
    head: CostHead<'a>,
}

/// Levels the ring holds: the three the head's depth taps read.
const RING: usize = 3;

impl<'a> AggregatorTop<'a> {
    /// The top with `skip` (volume channels → `C`) and `head` (`C` channels → cost).
    pub fn new(skip: Pointwise<'a>, head: CostHead<'a>) -> Result<Self, Error> {
        if skip.outputs() != head.channels() {
            return Err(Error::Dimensions("skip outputs differ from the head's channels"));
        }
        Ok(AggregatorTop { skip, head })
    }

    /// Feature channels `C` (the phases hold `8·C`).
    pub fn channels(&self) -> usize {
        self.head.channels()
    }

    /// f32s of scratch [`AggregatorTop::run`] needs for `v` and `channels` feature channels:
    /// the ring of three feature levels, one skip row per channel, one volume row per channel.
    pub fn scratch_len(v: &VolumeView<'_>, channels: usize) -> usize {
        channels * (RING * v.cells() + v.w()) + v.channels() * v.w()
    }

    /// The cost levels `planes` (`out`: `planes.len()·h·w`) of the head of
    /// `relu(up(phases) + relu(skip(V (⊙ W))))`, with `filter` (`L·h·w`) the `W` the skip
    /// reads (as [`Pointwise::run`]). The volume's `L`, `h` and `w` must be even. Each value
    /// is computed in the same order whatever the split into plane bands (one per thread) or
    /// the instruction set: every split gives bit-identical values.
    pub fn run(
        &self,
        phases: &[f32],
        v: &VolumeView<'_>,
        filter: Option<&[f32]>,
        planes: Range<usize>,
        out: &mut [f32],
        scratch: &mut [f32],
    ) -> Result<(), Error> {
        self.check(v, filter, &planes, out)?;
        check_len(
            "upsample phases",
            phases.len(),
            self.channels() * v.levels() * v.cells(),
        )?;
        check_len("upsample scratch", scratch.len(), Self::scratch_len(v, self.channels()))?;
        // Phase level `j` of channel `p` starts at `p·(L/2)·(h/2)·(w/2) + j·(h/2)·(w/2)`.
        let half_plane = v.cells() / 4;
        let mut whole = Whole {
            data: phases,
            half_plane,
            channel_stride: half_plane * v.levels() / 2,
        };
        self.levels(&mut whole, v, filter, planes, out, scratch)
    }

    /// f32s of scratch [`AggregatorTop::run_streamed`] needs: [`AggregatorTop::scratch_len`]'s
    /// and one level of the phases (`8·C·(h/2)·(w/2)`).
    pub fn streamed_scratch_len(v: &VolumeView<'_>, channels: usize) -> usize {
        Self::scratch_len(v, channels) + 2 * channels * v.cells()
    }

    /// [`AggregatorTop::run`] with the phases made one level at a time, as the top needs them:
    /// `phase_level(j, dst)` writes level `j` of every phase channel, `[8·C][h/2][w/2]`, into
    /// `dst`. Each is asked for once per call, in increasing order (a level of the phases
    /// feeds two consecutive full-resolution levels), so no more than one level of the phases
    /// is ever held: at 640×480 that is 1.2 MB instead of the whole 29.5 MB. The values are
    /// [`AggregatorTop::run`]'s, bit for bit, when `phase_level` writes the same phases.
    pub fn run_streamed<F>(
        &self,
        mut phase_level: F,
        v: &VolumeView<'_>,
        filter: Option<&[f32]>,
        planes: Range<usize>,
        out: &mut [f32],
        scratch: &mut [f32],
    ) -> Result<(), Error>
    where
        F: FnMut(usize, &mut [f32]) -> Result<(), Error>,
    {
        let c = self.channels();
        self.check(v, filter, &planes, out)?;
        check_len("upsample scratch", scratch.len(), Self::streamed_scratch_len(v, c))?;
        let (scratch, slot) = scratch.split_at_mut(Self::scratch_len(v, c));
        let mut one = Streamed {
            slot,
            held: None,
            make: &mut phase_level,
            half_plane: v.cells() / 4,
        };
        self.levels(&mut one, v, filter, planes, out, scratch)
    }

    /// The shape checks both forms share.
    fn check(
        &self,
        v: &VolumeView<'_>,
        filter: Option<&[f32]>,
        planes: &Range<usize>,
        out: &[f32],
    ) -> Result<(), Error> {
        let (levels, h, w) = (v.levels(), v.h(), v.w());
        if levels % 2 != 0 || h % 2 != 0 || w % 2 != 0 {
            return Err(Error::Dimensions("upsampled volume sides must be even"));
        }
        if v.channels() != self.skip.inputs() {
            return Err(Error::Dimensions("skip input channels differ from the volume's"));
        }
        if planes.start > planes.end || planes.end > levels {
            return Err(Error::Dimensions("upsample planes outside the volume"));
        }
        if let Some(f) = filter {
            check_len("filter", f.len(), levels * v.cells())?;
        }
        check_len("upsample output", out.len(), planes.len() * v.cells())
    }

    /// The ring walk over `planes`, each full-resolution level `l` made from level `l / 2`
    /// of the phases as `phases` gives it.
    fn levels<S: PhaseSource>(
        &self,
        phases: &mut S,
        v: &VolumeView<'_>,
        filter: Option<&[f32]>,
        planes: Range<usize>,
        out: &mut [f32],
        scratch: &mut [f32],
    ) -> Result<(), Error> {
        let (levels, h, w) = (v.levels(), v.h(), v.w());
        let c = self.channels();
        let plane = v.cells();
        let (ring, rest) = scratch.split_at_mut(c * RING * plane);
        let (skip_rows, volume_rows) = rest.split_at_mut(c * w);
        let mut level = |l: Option<usize>, slot: usize, ring: &mut [f32]| -> Result<(), Error> {
            match l {
                Some(l) => level_any(Level {
                    top: *self,
                    phases: phases.level(l / 2)?,
                    v,
                    filter,
                    l,
                    ring,
                    slot,
                    skip_rows: &mut *skip_rows,
                    volume_rows: &mut *volume_rows,
                }),
                None => (0..c).for_each(|k| ring[(k * RING + slot) * plane..][..plane].fill(0.0)),
            }
            Ok(())
        };
        let inside = |l: usize| l.checked_sub(1).filter(|&l| l < levels);
        let first = planes.start;
        for (i, l) in planes.enumerate() {
            if i == 0 {
                // Ring slots hold levels l − 1, l, l + 1 (zeros off the volume).
                for s in 0..RING {
                    level(inside(first + s), s, ring)?;
                }
            } else {
                for k in 0..c {
                    ring[k * RING * plane..][..RING * plane].copy_within(plane.., 0);
                }
                level(inside(l + 2), RING - 1, ring)?;
            }
            // The head over the three ring levels, output their middle one: its zero padding
            // in depth is the ring's zero slots at the volume's ends.
            self.head
                .run(ring, (RING, h, w), 1..2, &mut out[i * plane..][..plane])?;
        }
        Ok(())
    }
}

/// One level of the phases as the top reads it: phase channel `p`'s rows of that level start
/// at `p·channel_stride + level_offset`.
struct Phases<'a> {
    data: &'a [f32],
    channel_stride: usize,
    level_offset: usize,
}

/// Where [`AggregatorTop::levels`] gets level `j` of the phases.
trait PhaseSource {
    fn level(&mut self, j: usize) -> Result<Phases<'_>, Error>;
}

/// All the phases in one buffer, `[8·C][L/2][h/2][w/2]`.
struct Whole<'a> {
    data: &'a [f32],
    half_plane: usize,
    channel_stride: usize,
}

impl PhaseSource for Whole<'_> {
    fn level(&mut self, j: usize) -> Result<Phases<'_>, Error> {
        Ok(Phases {
            data: self.data,
            channel_stride: self.channel_stride,
            level_offset: j * self.half_plane,
        })
    }
}

/// One level of the phases at a time, `[8·C][h/2][w/2]` in `slot`, made on demand.
struct Streamed<'a, F> {
    slot: &'a mut [f32],
    held: Option<usize>,
    make: &'a mut F,
    half_plane: usize,
}

impl<F: FnMut(usize, &mut [f32]) -> Result<(), Error>> PhaseSource for Streamed<'_, F> {
    fn level(&mut self, j: usize) -> Result<Phases<'_>, Error> {
        if self.held != Some(j) {
            self.held = None; // a failed write leaves no level held
            (self.make)(j, self.slot)?;
            self.held = Some(j);
        }
        Ok(Phases {
            data: self.slot,
            channel_stride: self.half_plane,
            level_offset: 0,
        })
    }
}

/// Feature level `l`, all channels, into ring `slot`, its lengths checked.
struct Level<'a, 'v> {
    top: AggregatorTop<'a>,
    phases: Phases<'a>,
    v: &'a VolumeView<'v>,
    filter: Option<&'a [f32]>,
    l: usize,
    ring: &'a mut [f32],
    slot: usize,
    skip_rows: &'a mut [f32],
    volume_rows: &'a mut [f32],
}

dv_core::simd_dispatch!(
    /// [`level_rows`] for the best instruction set the CPU has.
    fn level_any(job: Level<'_, '_>) => level_rows
);

/// Row by row the skip mix, then `relu(P + relu(skip))` with each full-resolution column
/// taken from its phase.
#[inline(always)]
fn level_rows(job: Level<'_, '_>) {
    let Level {
        top,
        phases,
        v,
        filter,
        l,
        ring,
        slot,
        skip_rows,
        volume_rows,
    } = job;
    let (h, w) = (v.h(), v.w());
    let plane = v.cells();
    let half_w = w / 2;
    let Phases {
        data: phases,
        channel_stride,
        level_offset,
    } = phases;
    for y in 0..h {
        let at = l * plane + y * w;
        mix_row(&top.skip, v, filter, at, volume_rows, skip_rows, (w, 0));
        for (k, skip) in skip_rows.chunks_exact(w).enumerate() {
            let phase = 8 * k + 4 * (l % 2) + 2 * (y % 2);
            let start = level_offset + y / 2 * half_w;
            let even = &phases[phase * channel_stride + start..][..half_w];
            let odd = &phases[(phase + 1) * channel_stride + start..][..half_w];
            let dst = &mut ring[(k * RING + slot) * plane + y * w..][..w];
            for (((d, s), &e), &o) in dst.chunks_exact_mut(2).zip(skip.chunks_exact(2)).zip(even).zip(odd) {
                d[0] = (e + s[0].max(0.0)).max(0.0);
                d[1] = (o + s[1].max(0.0)).max(0.0);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testutil::lcg;
    use dv_core::volume::VolumeData;
    use half::f16;

    /// The unfused form: the skip over the whole volume, the interleave and ReLUs written
    /// out, then the head on the full feature volume.
    #[allow(clippy::too_many_arguments)]
    fn unfused(
        top: &AggregatorTop<'_>,
        skip: &Pointwise<'_>,
        head: &CostHead<'_>,
        phases: &[f32],
        v: &VolumeView<'_>,
        filter: Option<&[f32]>,
    ) -> Vec<f32> {
        let (c, l, h, w) = (top.channels(), v.levels(), v.h(), v.w());
        let n = l * h * w;
        let mut s = vec![0.0f32; c * n];
        let mut scratch = vec![0.0f32; Pointwise::scratch_len(v)];
        skip.run(v, filter, 0..c, &mut s, &mut scratch).unwrap();
        let (hl, hh, hw) = (l / 2, h / 2, w / 2);
        let mut x = vec![0.0f32; c * n];
        for k in 0..c {
            for z in 0..l {
                for y in 0..h {
                    for q in 0..w {
                        let p = 8 * k + 4 * (z % 2) + 2 * (y % 2) + q % 2;
                        let u = phases[((p * hl + z / 2) * hh + y / 2) * hw + q / 2];
                        let i = ((k * l + z) * h + y) * w + q;
                        x[i] = (u + s[i].max(0.0)).max(0.0);
                    }
                }
            }
        }
        let mut cost = vec![0.0f32; n];
        head.run(&x, (l, h, w), 0..l, &mut cost).unwrap();
        cost
    }

    #[test]
    fn matches_the_unfused_layers_and_bands_are_bit_identical() {
        for &(ci, c, (l, h, w)) in &[(3, 2, (6, 4, 10)), (2, 1, (2, 2, 2)), (4, 3, (8, 6, 70))] {
            let n = l * h * w;
            let vals = lcg(1, ci * n);
            let halves: Vec<f16> = vals.iter().map(|&x| f16::from_f32(x)).collect();
            let filt = lcg(2, n);
            let (sw, sb) = (lcg(3, c * ci), lcg(4, c));
            let (hw, phases) = (lcg(5, c * 27), lcg(6, c * n));
            let skip = Pointwise::new(&sw, &sb).unwrap();
            let head = CostHead::new(&hw, 0.125).unwrap();
            let top = AggregatorTop::new(skip, head).unwrap();
            for (data, f) in [
                (VolumeData::F32(&vals), None),
                (VolumeData::F16(&halves), Some(&filt[..])),
            ] {
                let v = VolumeView::new(data, ci, l, h, w).unwrap();
                let want = unfused(&top, &skip, &head, &phases, &v, f);
                let mut scratch = vec![0.0f32; AggregatorTop::scratch_len(&v, c)];
                let mut got = vec![0.0f32; n];
                top.run(&phases, &v, f, 0..l, &mut got, &mut scratch).unwrap();
                // The same products in the same order: the ring's zero levels add exact zeros
                // where the unfused head skips its depth padding.
                assert_eq!(got, want, "{ci} {c} {:?}", (l, h, w));
                let mut banded = vec![0.0f32; n];
                let (a, b) = banded.split_at_mut(n / l * (l / 2 + 1));
                top.run(&phases, &v, f, 0..l / 2 + 1, a, &mut scratch).unwrap();
                top.run(&phases, &v, f, l / 2 + 1..l, b, &mut scratch).unwrap();
                assert_eq!(got, banded);
            }
        }
    }

    #[test]
    fn streamed_phases_give_the_same_bits_one_level_at_a_time() {
        for &(ci, c, (l, h, w)) in &[(3, 2, (6, 4, 10)), (2, 1, (2, 2, 2)), (4, 3, (8, 6, 70))] {
            let n = l * h * w;
            let halves: Vec<f16> = lcg(1, ci * n).iter().map(|&x| f16::from_f32(x)).collect();
            let filt = lcg(2, n);
            let (sw, sb, hw, phases) = (lcg(3, c * ci), lcg(4, c), lcg(5, c * 27), lcg(6, c * n));
            let top =
                AggregatorTop::new(Pointwise::new(&sw, &sb).unwrap(), CostHead::new(&hw, 0.125).unwrap()).unwrap();
            let v = VolumeView::new(VolumeData::F16(&halves), ci, l, h, w).unwrap();
            let mut scratch = vec![0.0f32; AggregatorTop::scratch_len(&v, c)];
            let mut want = vec![0.0f32; n];
            top.run(&phases, &v, Some(&filt), 0..l, &mut want, &mut scratch)
                .unwrap();
            // Level j of phase channel p is `phases[p][j]`: copied out as the callback's level.
            let half_plane = n / 8;
            let level_len = 8 * c * half_plane / (l / 2);
            let copy = |j: usize, dst: &mut [f32]| {
                assert_eq!(dst.len(), level_len);
                for (p, d) in dst.chunks_exact_mut(level_len / (8 * c)).enumerate() {
                    d.copy_from_slice(&phases[(p * (l / 2) + j) * d.len()..][..d.len()]);
                }
                Ok(())
            };
            let mut scratch = vec![0.0f32; AggregatorTop::streamed_scratch_len(&v, c)];
            let bands = [0..l, 0..1, 1..l / 2 + 1, l / 2 + 1..l];
            for band in bands {
                let mut asked = Vec::new();
                let mut got = vec![0.0f32; band.len() * n / l];
                top.run_streamed(
                    |j, dst| {
                        asked.push(j);
                        copy(j, dst)
                    },
                    &v,
                    Some(&filt),
                    band.clone(),
                    &mut got,
                    &mut scratch,
                )
                .unwrap();
                assert_eq!(
                    got,
                    want[band.start * n / l..band.end * n / l],
                    "{ci} {c} {:?} {band:?}",
                    (l, h, w)
                );
                // Each level the band's ring reads (levels start − 1 ..= end), once, in order.
                let lo = band.start.saturating_sub(1) / 2;
                let hi = band.end.min(l - 1) / 2;
                let levels: Vec<usize> = if band.is_empty() {
                    Vec::new()
                } else {
                    (lo..=hi).collect()
                };
                assert_eq!(asked, levels, "{band:?}");
            }
            // A failing level stops the walk with its error.
            let mut out = vec![0.0f32; n];
            let failed = top.run_streamed(
                |j, _| {
                    if j == 0 {
                        Err(Error::NonFinite("phases"))
                    } else {
                        Ok(())
                    }
                },
                &v,
                None,
                0..l,
                &mut out,
                &mut scratch,
            );
            assert!(matches!(failed, Err(Error::NonFinite("phases"))));
            let short = top.run_streamed(copy, &v, None, 0..l, &mut out, &mut scratch[1..]);
            assert!(matches!(short, Err(Error::BufferSize { .. })));
        }
    }

    #[test]
    fn refuses_bad_shapes() {
        let (sw, hw) = ([1.0f32; 2], [0.0f32; 27]);
        let head = CostHead::new(&hw, 0.0).unwrap();
        let two = Pointwise::new(&sw, &[0.0, 0.0]).unwrap(); // 1 → 2 channels
        assert!(matches!(AggregatorTop::new(two, head), Err(Error::Dimensions(_))));
        let skip = Pointwise::new(&sw, &[0.0]).unwrap(); // 2 → 1
        let top = AggregatorTop::new(skip, head).unwrap();
        let data = [0.0f32; 2 * 2 * 2 * 4];
        let v = VolumeView::new(VolumeData::F32(&data), 2, 2, 2, 4).unwrap();
        let phases = [0.0f32; 16];
        let mut scratch = vec![0.0f32; AggregatorTop::scratch_len(&v, 1)];
        let mut out = [0.0f32; 16];
        assert!(top.run(&phases, &v, None, 0..2, &mut out, &mut scratch).is_ok());
        let bad = [
            top.run(&phases[1..], &v, None, 0..2, &mut out, &mut scratch),
            top.run(&phases, &v, None, 0..2, &mut out[1..], &mut scratch),
            top.run(&phases, &v, None, 0..2, &mut out, &mut scratch[1..]),
            top.run(&phases, &v, Some(&[1.0; 3]), 0..2, &mut out, &mut scratch),
        ];
        assert!(
            bad.iter().all(|r| matches!(r, Err(Error::BufferSize { .. }))),
            "{bad:?}"
        );
        assert!(matches!(
            top.run(&phases, &v, None, 1..3, &mut out, &mut scratch),
            Err(Error::Dimensions(_))
        ));
        let odd = VolumeView::new(VolumeData::F32(&data[..12]), 2, 2, 1, 3).unwrap();
        assert!(matches!(
            top.run(&phases, &odd, None, 0..2, &mut out, &mut scratch),
            Err(Error::Dimensions(_))
        ));
    }
}
