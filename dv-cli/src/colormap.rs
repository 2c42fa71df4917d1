//! A perceptually uniform colour map (viridis, sampled at nine stops and interpolated) for
//! disparity pictures, with a colour-bar legend strip under the image.

/// Viridis at 0, 1/8, …, 1.
const STOPS: [[u8; 3]; 9] = [
    [0x44, 0x01, 0x54],
    [0x47, 0x2d, 0x7b],
    [0x3b, 0x52, 0x8b],
    [0x2c, 0x72, 0x8e],
    [0x21, 0x91, 0x8c],
    [0x28, 0xae, 0x80],
    [0x5e, 0xc9, 0x62],
    [0xad, 0xdc, 0x30],
    [0xfd, 0xe7, 0x25],
];

/// Unknown pixels.
const UNKNOWN: [u8; 3] = [0, 0, 0];

/// Colour of `t ∈ [0, 1]` (clamped).
pub fn color(t: f32) -> [u8; 3] {
    let t = if t.is_nan() { 0.0 } else { t.clamp(0.0, 1.0) } * 8.0;
    let i = (t as usize).min(7);
    let f = t - i as f32;
    let (a, b) = (STOPS[i], STOPS[i + 1]);
    core::array::from_fn(|c| (a[c] as f32 + (b[c] as f32 - a[c] as f32) * f).round() as u8)
}

/// The range used when none is given: 0 to the largest finite value (at least 1).
pub fn auto_range(values: &[f32]) -> (f32, f32) {
    let hi = values.iter().copied().filter(|v| v.is_finite()).fold(0.0f32, f32::max);
    (0.0, hi.max(1.0))
}

/// `(0, the 99th percentile)` of the finite values: a range a few stray pixels cannot flatten
/// (real pairs without ground truth have some). Only the full build's demo has such a pair.
#[cfg(any(feature = "onnx", test))]
pub fn robust_range(values: &[f32]) -> (f32, f32) {
    let mut v: Vec<f32> = values.iter().copied().filter(|v| v.is_finite()).collect();
    if v.is_empty() {
        return (0.0, 1.0);
    }
    let k = (v.len() - 1) * 99 / 100;
    let (_, hi, _) = v.select_nth_unstable_by(k, f32::total_cmp);
    (0.0, hi.max(1.0))
}

/// Height of the legend strip: a 3-row gap, a 12-row gradient, tick marks at quarters.
pub const LEGEND_ROWS: usize = 20;

/// RGB8 picture of `values` (`width × height`) mapped over `[lo, hi]`, with the legend strip
/// appended at the bottom when `legend` is set. Unknown (non-finite) pixels are black.
pub fn render(values: &[f32], width: usize, height: usize, (lo, hi): (f32, f32), legend: bool) -> Vec<u8> {
    let span = (hi - lo).max(f32::MIN_POSITIVE);
    let rows = height + if legend { LEGEND_ROWS } else { 0 };
    let mut out = Vec::with_capacity(width * rows * 3);
    for &v in &values[..width * height] {
        out.extend_from_slice(&if v.is_finite() { color((v - lo) / span) } else { UNKNOWN });
    }
    if legend {
        let denom = (width.max(2) - 1) as f32;
        for r in 0..LEGEND_ROWS {
            for x in 0..width {
                let px = match r {
                    0..=2 => [255, 255, 255],
                    3..=14 => color(x as f32 / denom),
                    _ => {
                        // Ticks at 0, ¼, ½, ¾ and 1 of the range.
                        let q = x as f32 / denom * 4.0;
                        if (q - q.round()).abs() * denom / 4.0 < 1.0 {
                            [0, 0, 0]
                        } else {
                            [255, 255, 255]
                        }
                    }
                };
                out.extend_from_slice(&px);
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ends_and_monotone_lightness() {
        assert_eq!(color(0.0), STOPS[0]);
        assert_eq!(color(1.0), STOPS[8]);
        assert_eq!(color(-3.0), STOPS[0]);
        assert_eq!(color(f32::NAN), STOPS[0]);
        // Viridis gets lighter along the map: a rough luma check over 100 samples.
        let luma = |c: [u8; 3]| 0.299 * c[0] as f32 + 0.587 * c[1] as f32 + 0.114 * c[2] as f32;
        let l: Vec<f32> = (0..=100).map(|i| luma(color(i as f32 / 100.0))).collect();
        assert!(l.windows(2).all(|w| w[1] >= w[0] - 0.5), "{l:?}");
    }

    #[test]
    fn robust_range_ignores_a_stray_percent() {
        let mut v: Vec<f32> = (0..1000).map(|i| i as f32 / 10.0).collect(); // 0 .. 99.9
        v.extend([5000.0; 5]); // stray pixels (0.5 %)
        v.push(f32::NAN);
        let (lo, hi) = robust_range(&v);
        assert_eq!(lo, 0.0);
        assert!((98.0..100.0).contains(&hi), "{hi}");
        assert_eq!(robust_range(&[f32::NAN]), (0.0, 1.0));
    }

    #[test]
    fn render_size_and_unknowns() {
        let v = [0.0, 1.0, f32::NAN, 2.0];
        let img = render(&v, 2, 2, (0.0, 2.0), true);
        assert_eq!(img.len(), 2 * (2 + LEGEND_ROWS) * 3);
        assert_eq!(img[6..9], UNKNOWN);
        assert_eq!(img[9..12], STOPS[8]);
    }
}
