//! The reference bundle and the demo sample, compiled into the binary so `dv` needs no files.
//! The full build embeds the ONNX bundle (`models/bundle`); the drone build (no `onnx` feature)
//! embeds its NNEF conversion (`models/bundle-nnef`, made by `dv model convert`).

use dv_tract::Bundle;
use std::collections::BTreeMap;

macro_rules! files {
    ($dir:literal: $($name:literal),* $(,)?) => {
        &[$(($name, include_bytes!(concat!("../../models/", $dir, "/", $name)) as &[u8])),*]
    };
}

#[cfg(feature = "onnx")]
const BUNDLE: &[(&str, &[u8])] = files!("bundle":
    "model.toml", "time_bias.bin", "encoder.onnx", "base_aggregator.onnx", "aggregator.onnx",
    "base_aggregator.int8.onnx", "aggregator.int8.onnx");

// NNEF graphs are fixed to sizes: the demo's 320x128, VGA and 720p (padded to 16).
#[cfg(not(feature = "onnx"))]
const BUNDLE: &[(&str, &[u8])] = files!("bundle-nnef":
    "model.toml", "time_bias.bin",
    "encoder.320x128.nnef.tgz", "base_aggregator.320x128.nnef.tgz", "aggregator.320x128.nnef.tgz",
    "encoder.640x480.nnef.tgz", "base_aggregator.640x480.nnef.tgz", "aggregator.640x480.nnef.tgz",
    "encoder.1280x720.nnef.tgz", "base_aggregator.1280x720.nnef.tgz", "aggregator.1280x720.nnef.tgz");

/// The built-in reference bundle (validated like any other).
pub fn bundle() -> dv_tract::Result<Bundle> {
    let files: BTreeMap<String, Vec<u8>> = BUNDLE.iter().map(|(n, b)| (n.to_string(), b.to_vec())).collect();
    Bundle::from_files(files)
}

/// The demo pair: a synthetic scene, 320×128 (test seed 2 000 000 of generator version 1).
pub const SAMPLE_LEFT: &[u8] = include_bytes!("../assets/sample/left.png");
/// Its right view.
pub const SAMPLE_RIGHT: &[u8] = include_bytes!("../assets/sample/right.png");
/// Its ground-truth disparity (PFM).
pub const SAMPLE_DISPARITY: &[u8] = include_bytes!("../assets/sample/disp.pfm");

/// A real rectified pair for the demo (no ground truth): the OAK-D `living_room` pair that the
/// PyPI package stereodemo ships, 640×480 grey. The drone build leaves it out (binary size).
#[cfg(feature = "onnx")]
pub mod real {
    /// The pair's name in stereodemo's data set.
    pub const NAME: &str = "living_room";
    /// Left view (PNG).
    pub const LEFT: &[u8] = include_bytes!("../../tests/data/oakd/living_room_left.png");
    /// Right view (PNG).
    pub const RIGHT: &[u8] = include_bytes!("../../tests/data/oakd/living_room_right.png");
    /// Its licence (MIT), written next to the demo's copies of the images.
    pub const LICENSE: &str = include_str!("../../tests/data/oakd/LICENSE");
    /// `fx · baseline` from the pair's calibration (451.03 px, 0.075 m): depth = this / disparity.
    pub const FX_BASELINE_M: f32 = 451.034_45 * 0.075;
}
