//! Stereo metrics on the DESIGN §6 mask: `0 < gt < maxdisp` and finite.

use crate::error::{check_len, Error};

/// Per-image metrics. Shares are fractions in `[0, 1]`.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Metrics {
    /// Mean absolute error (pixels).
    pub epe: f64,
    /// Share of pixels with error > 1 px.
    pub bad1: f64,
    /// Share with error > 2 px.
    pub bad2: f64,
    /// Share with error > 3 px.
    pub bad3: f64,
    /// KITTI D1: share with error > 3 px and > 5 % of the ground truth.
    pub d1: f64,
    /// Pixels evaluated.
    pub count: usize,
}

/// Compares a prediction with ground truth; pixels outside the mask are skipped. A
/// non-finite prediction inside the mask is an error, not a silent outlier.
pub fn evaluate(pred: &[f32], gt: &[f32], maxdisp: f32) -> Result<Metrics, Error> {
    check_len("prediction", pred.len(), gt.len())?;
    let (mut sum, mut b1, mut b2, mut b3, mut d1, mut n) = (0.0f64, 0usize, 0usize, 0usize, 0usize, 0usize);
    for (&p, &g) in pred.iter().zip(gt) {
        if !(g.is_finite() && g > 0.0 && g < maxdisp) {
            continue;
        }
        if !p.is_finite() {
            return Err(Error::NonFinite("prediction"));
        }
        let e = (p - g).abs();
        sum += e as f64;
        b1 += (e > 1.0) as usize;
        b2 += (e > 2.0) as usize;
        b3 += (e > 3.0) as usize;
        d1 += (e > 3.0 && e > 0.05 * g) as usize;
        n += 1;
    }
    if n == 0 {
        return Ok(Metrics::default());
    }
    let f = n as f64;
    Ok(Metrics {
        epe: sum / f,
        bad1: b1 as f64 / f,
        bad2: b2 as f64 / f,
        bad3: b3 as f64 / f,
        d1: d1 as f64 / f,
        count: n,
    })
}

/// Averages per-image metrics over images (DESIGN §6: per image, then over images); images
/// with no valid pixel are left out.
#[derive(Debug, Clone, Copy, Default)]
pub struct Mean {
    sum: Metrics,
    images: usize,
}

impl Mean {
    /// Adds one image.
    pub fn add(&mut self, m: &Metrics) {
        if m.count == 0 {
            return;
        }
        self.sum.epe += m.epe;
        self.sum.bad1 += m.bad1;
        self.sum.bad2 += m.bad2;
        self.sum.bad3 += m.bad3;
        self.sum.d1 += m.d1;
        self.sum.count += m.count;
        self.images += 1;
    }

    /// Images averaged so far.
    pub fn images(&self) -> usize {
        self.images
    }

    /// The mean over images (`count` is the total of evaluated pixels).
    pub fn mean(&self) -> Metrics {
        if self.images == 0 {
            return Metrics::default();
        }
        let f = self.images as f64;
        Metrics {
            epe: self.sum.epe / f,
            bad1: self.sum.bad1 / f,
            bad2: self.sum.bad2 / f,
            bad3: self.sum.bad3 / f,
            d1: self.sum.d1 / f,
            count: self.sum.count,
        }
    }
}
