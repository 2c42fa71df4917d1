//! Cost-volume construction from 1/4-resolution features (paper Eq. 1 and 2; DESIGN §4).
//!
//! Layout `[C][L][h][w]`, row-major: the `G` group-wise correlation channels (the *mean* of the
//! products within each group, Eq. 2), then the `Fc` left features, then the `Fc` right
//! features taken at `x − l` (concatenation, Eq. 1). Every channel is zero where `x < l`, as
//! GwcNet does. The volume is written straight into an f16 or f32 buffer; storing it in f16
//! halves the largest buffer of a frame.

use crate::error::{check_len, Error};
use half::f16;

/// Columns converted at once in [`build`] (a stack buffer of f32).
const CHUNK: usize = 256;

/// A scalar a volume can be stored in.
pub trait Element: Copy + Default + Send + Sync + 'static {
    /// Rounds an f32 into the storage type.
    fn from_f32(v: f32) -> Self;
    /// Widens to f32.
    fn to_f32(self) -> f32;
    /// Rounds a slice into the storage type (`dst.len() == src.len()`).
    fn from_f32_slice(src: &[f32], dst: &mut [Self]) {
        for (d, &v) in dst.iter_mut().zip(src) {
            *d = Self::from_f32(v);
        }
    }
    /// Runs a checked volume build (`build_channels`) into this type.
    #[doc(hidden)]
    #[allow(private_interfaces)] // sealed by the crate-private argument
    fn fill(job: Build<'_, Self>) {
        fill(job)
    }
}

impl Element for f32 {
    #[inline]
    fn from_f32(v: f32) -> Self {
        v
    }
    #[inline]
    fn to_f32(self) -> f32 {
        self
    }
}

impl Element for f16 {
    #[inline]
    fn from_f32(v: f32) -> Self {
        f16::from_f32(v)
    }
    #[inline]
    fn to_f32(self) -> f32 {
        f16::to_f32(self)
    }
    fn from_f32_slice(src: &[f32], dst: &mut [Self]) {
        narrow(src, dst);
    }
    #[allow(private_interfaces)]
    fn fill(job: Build<'_, Self>) {
        fill_f16_any(job)
    }
}

/// Rounds `src` into `dst` (same length; the shorter bounds both) to nearest, ties to even,
/// exactly as [`f16::from_f32`](half::f16::from_f32) does for every f32 (NaNs keep `half`'s
/// quiet bit and top payload bits).
///
/// Why by hand: `half`'s slice conversion is a hardware one only where it detects F16C or
/// FP16 at run time, and otherwise (the Pi 4's Cortex-A72, armv7, `no_std` builds) converts one
/// value at a time with branches; the volume build rounds all 29.5 MB of the volume (640×480)
/// once a frame. This form is integer work and one float add, branch-free, so it vectorises
/// (the rounding of f16 subnormals is the float add's own, round to nearest even).
#[inline]
pub(crate) fn narrow(src: &[f32], dst: &mut [f16]) {
    // The smallest f32 magnitude that overflows f16's range when rounded: 65520.
    const OVERFLOW: u32 = 0x477f_f000;
    // Below 2⁻¹⁴ the result is subnormal (or zero) in f16.
    const NORMAL: u32 = 113 << 23;
    // 0.5 (as f32): adding it to |v| < 2⁻¹⁴ puts v's f16 subnormal mantissa, rounded to
    // nearest even by the addition itself, in the low bits.
    const DENORMAL_MAGIC: f32 = 0.5;
    for (d, &v) in dst.iter_mut().zip(src) {
        let x = v.to_bits();
        let sign = (x >> 16) & 0x8000;
        let a = x & 0x7fff_ffff;
        // Normal f16: rebias the exponent, round the 13 dropped bits to nearest even.
        let odd = (a >> 13) & 1;
        let normal = (a.wrapping_sub((127 - 15) << 23).wrapping_add(0x0fff + odd)) >> 13;
        let subnormal = (f32::from_bits(a) + DENORMAL_MAGIC)
            .to_bits()
            .wrapping_sub(DENORMAL_MAGIC.to_bits());
        let special = if a > 0x7f80_0000 {
            0x7e00 | ((a & 0x007f_ffff) >> 13) // NaN: quiet, top payload bits
        } else {
            0x7c00 // infinity, and finite values past f16's range
        };
        let bits = if a >= OVERFLOW {
            special
        } else if a < NORMAL {
            subnormal
        } else {
            normal
        };
        *d = f16::from_bits((bits | sign) as u16);
    }
}

/// Widens `src` into `dst` (same length; the shorter bounds both), exactly as
/// [`f16::to_f32`](half::f16::to_f32) does for every non-NaN value (a NaN stays a quiet NaN).
///
/// Why by hand: without the FP16 extension (the Pi 4's Cortex-A72, Cortex-A53/A57, every
/// armv7 core) `half`'s slice conversion takes its software path, one value at a time with
/// branches, and this runs on every read of the f16 cost volume (every aggregator pass). This
/// form is branch-free integer work and one exact multiply, so it vectorises with whatever SIMD
/// the caller is compiled for (the dispatched kernels inline it). On x86-64 with F16C it
/// measured the same as `half`'s hardware path (criterion `down_c16_o16_filtered`, both bound by
/// the loads of the 29 MB volume).
#[inline(always)]
pub(crate) fn widen(src: &[f16], dst: &mut [f32]) {
    /// 2¹¹²: moves an f16 exponent (bias 15) placed in the f32 exponent field (bias 127) to
    /// its value; exact, and it makes f16 subnormals (f32 subnormals here) normal.
    const REBIAS: f32 = f32::from_bits((127 + 112) << 23);
    for (d, s) in dst.iter_mut().zip(src) {
        let h = s.to_bits() as u32;
        let magnitude = (h & 0x7fff) << 13;
        let finite = f32::from_bits(magnitude) * REBIAS;
        // Exponent all ones: infinity, or NaN made quiet (as `half` does).
        let special = magnitude | 0x7f80_0000 | if magnitude > 0x0f80_0000 { 0x0040_0000 } else { 0 };
        let bits = if magnitude >= 0x0f80_0000 {
            special
        } else {
            finite.to_bits()
        };
        *d = f32::from_bits(bits | (h & 0x8000) << 16);
    }
}

/// Which volume the encoder's features are turned into.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Recipe {
    /// Group-wise correlation groups `G` (0: none).
    pub groups: usize,
    /// Channels of each correlation feature map `F` (a multiple of `G`).
    pub gwc_features: usize,
    /// Concatenation features per view `Fc` (0: none).
    pub cat_features: usize,
}

impl Recipe {
    /// Volume channels `C = G + 2·Fc`.
    pub fn channels(&self) -> usize {
        self.groups + 2 * self.cat_features
    }

    /// The relative work of building volume channel `c` (for splitting a build into balanced
    /// bands of channels, [`build_channels`]): a correlation channel sums `F/G` products per
    /// element, a concatenation channel only converts and stores, so `F/G + 1` against `1`
    /// (0 past the last channel).
    pub fn channel_work(&self, c: usize) -> usize {
        if c < self.groups {
            self.gwc_features / self.groups + 1
        } else if c < self.channels() {
            1
        } else {
            0
        }
    }

    fn validate(&self) -> Result<(), Error> {
        if self.channels() == 0 {
            return Err(Error::Dimensions("volume recipe has no channels"));
        }
        if (self.groups == 0) != (self.gwc_features == 0) {
            return Err(Error::Dimensions(
                "groups and correlation features must both be zero or both non-zero",
            ));
        }
        if self.groups != 0 && !self.gwc_features.is_multiple_of(self.groups) {
            return Err(Error::Dimensions("correlation features are not a multiple of groups"));
        }
        Ok(())
    }
}

/// The encoder's 1/4-resolution feature maps, each `[channels][h][w]` row-major f32.
#[derive(Debug, Clone, Copy)]
pub struct Features<'a> {
    /// Left correlation features `[F][h][w]`.
    pub gwc_left: &'a [f32],
    /// Right correlation features `[F][h][w]`.
    pub gwc_right: &'a [f32],
    /// Left concatenation features `[Fc][h][w]`.
    pub cat_left: &'a [f32],
    /// Right concatenation features `[Fc][h][w]`.
    pub cat_right: &'a [f32],
    /// Rows of the maps.
    pub h: usize,
    /// Columns of the maps.
    pub w: usize,
}

/// Builds the volume of `recipe` over `levels` disparities into `out` (`C·L·h·w` elements).
pub fn build<T: Element>(recipe: &Recipe, feats: &Features<'_>, levels: usize, out: &mut [T]) -> Result<(), Error> {
    build_channels(recipe, feats, levels, 0..recipe.channels(), out)
}

/// [`build`] for the volume channels `channels` only, into `out` (`channels.len()·L·h·w`
/// elements, channel `channels.start` first): the same values as those channels of the whole
/// volume, so disjoint ranges can be built on separate threads.
pub fn build_channels<T: Element>(
    recipe: &Recipe,
    feats: &Features<'_>,
    levels: usize,
    channels: core::ops::Range<usize>,
    out: &mut [T],
) -> Result<(), Error> {
    recipe.validate()?;
    if channels.start > channels.end || channels.end > recipe.channels() {
        return Err(Error::Dimensions("volume channels outside the recipe"));
    }
    let (h, w) = (feats.h, feats.w);
    let plane = h * w;
    check_len("gwc_left", feats.gwc_left.len(), recipe.gwc_features * plane)?;
    check_len("gwc_right", feats.gwc_right.len(), recipe.gwc_features * plane)?;
    check_len("cat_left", feats.cat_left.len(), recipe.cat_features * plane)?;
    check_len("cat_right", feats.cat_right.len(), recipe.cat_features * plane)?;
    check_len("volume", out.len(), channels.len() * levels * plane)?;
    if levels == 0 {
        return Err(Error::Dimensions("levels must be non-zero"));
    }
    T::fill(Build {
        recipe,
        feats,
        levels,
        channels,
        out,
    });
    Ok(())
}

/// [`build_channels`]' arguments, checked.
pub(crate) struct Build<'a, T> {
    recipe: &'a Recipe,
    feats: &'a Features<'a>,
    levels: usize,
    channels: core::ops::Range<usize>,
    out: &'a mut [T],
}

/// [`build_channels`]' loops (inlined into the dispatched copies).
#[inline(always)]
fn fill<T: Element>(job: Build<'_, T>) {
    let Build {
        recipe,
        feats,
        levels,
        channels,
        out,
    } = job;
    let (h, w) = (feats.h, feats.w);
    let plane = h * w;
    // Zero only where x < l (everything else is written below).
    for row in out.chunks_exact_mut(w).enumerate().map(|(i, r)| (i / h % levels, r)) {
        let (l, r) = row;
        r[..l.min(w)].fill(T::default());
    }
    let per_group = recipe.gwc_features.checked_div(recipe.groups).unwrap_or(0);
    let channel_len = levels * plane;
    // Rows are done in chunks of x through an f32 buffer: the products are summed over the
    // group's features feature by feature (a loop over x that vectorises; per x the same
    // order as before, so the same bits), then the chunk is rounded in one slice conversion.
    let mut acc = [0.0f32; CHUNK];
    // Channel `c` of the volume is `out`'s channel `c − first`.
    let first = channels.start;
    for g in channels.start.min(recipe.groups)..channels.end.min(recipe.groups) {
        let dst = &mut out[(g - first) * channel_len..][..channel_len];
        for l in 0..levels.min(w) {
            for y in 0..h {
                let row = &mut dst[(l * h + y) * w..][..w];
                for x0 in (l..w).step_by(CHUNK) {
                    let n = CHUNK.min(w - x0);
                    let acc = &mut acc[..n];
                    acc.fill(0.0);
                    for k in 0..per_group {
                        let base = (g * per_group + k) * plane + y * w;
                        let left = &feats.gwc_left[base + x0..][..n];
                        let right = &feats.gwc_right[base + x0 - l..][..n];
                        for ((a, &p), &q) in acc.iter_mut().zip(left).zip(right) {
                            *a += p * q;
                        }
                    }
                    // Sum then divide, as `mean` does: the reference can match exactly.
                    for a in acc.iter_mut() {
                        *a /= per_group as f32;
                    }
                    T::from_f32_slice(acc, &mut row[x0..x0 + n]);
                }
            }
        }
    }
    let fc = recipe.cat_features;
    for (side, src) in [feats.cat_left, feats.cat_right].into_iter().enumerate() {
        for k in 0..fc {
            let c = recipe.groups + side * fc + k;
            if !channels.contains(&c) {
                continue;
            }
            let dst = &mut out[(c - first) * channel_len..][..channel_len];
            for l in 0..levels.min(w) {
                // Left features stay at x, right features are read at x − l.
                let shift = if side == 0 { 0 } else { l };
                for y in 0..h {
                    let s = &src[k * plane + y * w..][..w];
                    let row = &mut dst[(l * h + y) * w..][..w];
                    T::from_f32_slice(&s[l - shift..w - shift], &mut row[l..]);
                }
            }
        }
    }
}

/// [`fill`] into f16.
#[inline(always)]
fn fill_f16(job: Build<'_, f16>) {
    fill(job)
}

crate::simd_dispatch!(
    /// [`fill_f16`] for the best instruction set the CPU has (the same bits either way: the
    /// sums run in one order, and [`narrow`] is exact).
    fn fill_f16_any(job: Build<'_, f16>) => fill_f16
);

/// The stored elements of a volume.
#[derive(Debug, Clone, Copy)]
pub enum VolumeData<'a> {
    /// Half-precision storage (the default between steps).
    F16(&'a [f16]),
    /// Single-precision storage.
    F32(&'a [f32]),
}

/// A read-only `[C][L][h][w]` volume in f16 or f32.
#[derive(Debug, Clone, Copy)]
pub struct VolumeView<'a> {
    data: VolumeData<'a>,
    channels: usize,
    levels: usize,
    h: usize,
    w: usize,
}

impl<'a> VolumeView<'a> {
    /// Wraps stored elements, checking their count against `C·L·h·w`.
    pub fn new(data: VolumeData<'a>, channels: usize, levels: usize, h: usize, w: usize) -> Result<Self, Error> {
        let len = match data {
            VolumeData::F16(d) => d.len(),
            VolumeData::F32(d) => d.len(),
        };
        if channels == 0 || levels == 0 || h == 0 || w == 0 {
            return Err(Error::Dimensions("volume dimensions must be non-zero"));
        }
        check_len("volume", len, channels * levels * h * w)?;
        Ok(VolumeView {
            data,
            channels,
            levels,
            h,
            w,
        })
    }

    /// Channels `C`.
    pub fn channels(&self) -> usize {
        self.channels
    }
    /// Disparity levels `L`.
    pub fn levels(&self) -> usize {
        self.levels
    }
    /// Rows `h`.
    pub fn h(&self) -> usize {
        self.h
    }
    /// Columns `w`.
    pub fn w(&self) -> usize {
        self.w
    }
    /// Cells per level (`h·w`).
    pub fn cells(&self) -> usize {
        self.h * self.w
    }
    /// Elements (`C·L·h·w`).
    pub fn len(&self) -> usize {
        self.channels * self.levels * self.cells()
    }
    /// Whether the volume has no elements (never, for a constructed view).
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// The stored elements.
    pub fn data(&self) -> VolumeData<'a> {
        self.data
    }

    /// Channel `c`'s `dst.len()` values from cell `at` (`l·h·w + y·w + x`) widened to f32,
    /// times `filter`'s values at the same cells when given (the product `V ⊙ W`, Eq. 9, in
    /// f32 as a graph computes it), for `dv-kernels`; panics when the row runs past the volume.
    #[inline(always)]
    pub fn row_f32(&self, c: usize, at: usize, filter: Option<&[f32]>, dst: &mut [f32]) {
        let (w, src) = (dst.len(), c * self.levels * self.cells() + at);
        match self.data {
            VolumeData::F16(d) => widen(&d[src..src + w], dst),
            VolumeData::F32(d) => dst.copy_from_slice(&d[src..src + w]),
        }
        if let Some(f) = filter {
            for (x, f) in dst.iter_mut().zip(&f[at..at + w]) {
                *x *= f;
            }
        }
    }

    /// Widens channel `c` (`L·h·w` values) into `out`.
    pub fn read_channel(&self, c: usize, out: &mut [f32]) -> Result<(), Error> {
        let n = self.levels * self.cells();
        if c >= self.channels {
            return Err(Error::Dimensions("channel index out of range"));
        }
        check_len("channel", out.len(), n)?;
        match self.data {
            VolumeData::F16(d) => widen(&d[c * n..(c + 1) * n], out),
            VolumeData::F32(d) => out.copy_from_slice(&d[c * n..(c + 1) * n]),
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::widen;
    use half::f16;

    /// f32s round to `half`'s f16, bit for bit: every f16 value, the midpoints between
    /// neighbours and their f32 neighbours (the ties and near-ties), and a sweep of every
    /// 4099th f32 bit pattern (subnormals, overflow, infinities, NaNs), one at a time and as
    /// one slice.
    #[test]
    fn narrow_rounds_as_half_does() {
        let mut inputs = Vec::new();
        for h in 0..=0xffffu32 {
            let v = f16::from_bits(h as u16).to_f32();
            let next = f16::from_bits((h + 1) as u16).to_f32();
            inputs.push(v);
            if v.is_finite() && next.is_finite() && h & 0x7fff != 0x7bff && h != 0x7fff {
                let mid = ((f64::from(v) + f64::from(next)) / 2.0) as f32;
                let b = mid.to_bits();
                inputs.extend([mid, f32::from_bits(b + 1), f32::from_bits(b.saturating_sub(1))]);
            }
        }
        inputs.extend((0..=u32::MAX).step_by(4099).map(f32::from_bits));
        inputs.extend([65504.0, 65519.99, 65520.0, f32::MAX, f32::MIN_POSITIVE, 1e-8, -1e-8]);
        let mut out = vec![f16::ZERO; inputs.len()];
        super::narrow(&inputs, &mut out);
        for (&v, got) in inputs.iter().zip(&out) {
            let mut one = [f16::ZERO];
            super::narrow(&[v], &mut one);
            let want = f16::from_f32(v);
            assert_eq!(got.to_bits(), want.to_bits(), "{v:e} ({:#010x})", v.to_bits());
            assert_eq!(one[0].to_bits(), got.to_bits(), "{:#010x}", v.to_bits());
        }
    }

    /// Every one of the 65 536 f16 values widens to `half`'s f32, bit for bit (NaNs: to a
    /// NaN), one at a time and as one slice (the vectorised loop).
    #[test]
    fn widen_is_exact_for_every_f16() {
        let all: [f16; 65_536] = core::array::from_fn(|i| f16::from_bits(i as u16));
        let mut out = [0.0f32; 65_536];
        widen(&all, &mut out);
        for (h, &got) in all.iter().zip(&out) {
            let mut one = [0.0f32];
            widen(core::slice::from_ref(h), &mut one);
            let want = h.to_f32();
            if want.is_nan() {
                assert!(got.is_nan() && one[0].is_nan(), "{:#06x}", h.to_bits());
            } else {
                assert_eq!(got.to_bits(), want.to_bits(), "{:#06x}", h.to_bits());
                assert_eq!(one[0].to_bits(), want.to_bits(), "{:#06x}", h.to_bits());
            }
        }
    }
}
