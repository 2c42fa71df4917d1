//! Video warm start (DESIGN §1.8): when the previous frame's answer may stand for the base pass.
//!
//! The rule is per frame, not per pixel (a base pass cannot run on part of the image): warm
//! when the previous frame ran at the same size, its answer was sure at most of its pixels,
//! and the view has not cut to another scene. The prior is not warped for camera motion: the
//! DDIM steps see the new volume and move the answer to it.

use crate::pipeline::{Image, Output};

/// The warm-start rule and the previous frame it compares against.
#[derive(Debug, Clone)]
pub struct WarmStart {
    /// Scene cut: a mean absolute difference of the two left images' grey 8×8-block means
    /// above this many grey levels (0–255) means a new scene, so a cold start.
    pub cut: f32,
    /// A pixel is sure when its uncertainty is under this many pixels.
    pub sure_px: f32,
    /// The share of sure pixels (0–1) the previous frame needs to stand for the base pass.
    pub min_sure: f32,
    prev: Option<Previous>,
    /// The last recorded answer was too unsure to keep.
    unsure: bool,
}

#[derive(Debug, Clone)]
struct Previous {
    size: (usize, usize),
    thumb: Vec<f32>,
    disparity: Vec<f32>,
}

/// Why a frame started as it did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(usize)]
pub enum Start {
    /// From the previous frame's answer.
    Warm,
    /// With the base pass: no usable previous frame (the first, another size, or a failure).
    Cold,
    /// With the base pass: the view changed too much since the previous frame.
    SceneCut,
    /// With the base pass: the previous answer was unsure at too many pixels.
    Unsure,
}

impl Default for WarmStart {
    fn default() -> Self {
        WarmStart::new()
    }
}

/// Grey means of 8×8 blocks (partial blocks at the edges dropped).
fn thumbnail(im: &Image<'_>) -> Vec<f32> {
    let (bw, bh) = (im.width / 8, im.height / 8);
    let mut t = vec![0.0f32; bw * bh];
    for y in 0..bh * 8 {
        let row = &im.rgb[y * im.width * 3..][..bw * 8 * 3];
        for (x, px) in row.chunks_exact(3).enumerate() {
            t[(y / 8) * bw + x / 8] += f32::from(px[0]) + f32::from(px[1]) + f32::from(px[2]);
        }
    }
    t.iter_mut().for_each(|v| *v /= 3.0 * 64.0);
    t
}

impl WarmStart {
    /// The rule with its defaults (chosen on the generator's validation sequences,
    /// `models/README.md`).
    pub fn new() -> WarmStart {
        WarmStart {
            cut: 12.0,
            sure_px: 4.0,
            min_sure: 0.8,
            prev: None,
            unsure: false,
        }
    }

    /// How the frame with left image `left` should start, and the prior when warm.
    pub fn decide(&self, left: &Image<'_>) -> (Start, Option<&[f32]>) {
        let Some(p) = &self.prev else {
            return (if self.unsure { Start::Unsure } else { Start::Cold }, None);
        };
        if p.size != (left.width, left.height) {
            return (Start::Cold, None);
        }
        let thumb = thumbnail(left);
        let mad = thumb.iter().zip(&p.thumb).map(|(a, b)| (a - b).abs()).sum::<f32>() / thumb.len().max(1) as f32;
        if mad > self.cut {
            return (Start::SceneCut, None);
        }
        (Start::Warm, Some(&p.disparity))
    }

    /// Records a finished frame: the next frame compares against it. An answer unsure at
    /// too many pixels is not kept (the next frame starts cold, as [`Start::Unsure`]);
    /// returns whether it was kept.
    pub fn record(&mut self, left: &Image<'_>, out: &Output) -> bool {
        let sure = out.uncertainty.iter().filter(|u| **u < self.sure_px).count();
        if (sure as f32) < self.min_sure * out.uncertainty.len() as f32 {
            self.prev = None;
            self.unsure = true;
            return false;
        }
        self.unsure = false;
        self.prev = Some(Previous {
            size: (out.width, out.height),
            thumb: thumbnail(left),
            disparity: out.disparity.clone(),
        });
        true
    }

    /// Forgets the previous frame (e.g. after a frame failed): the next starts cold.
    pub fn reset(&mut self) {
        self.prev = None;
        self.unsure = false;
    }
}
