//! The graphs' arithmetic precision and the bundle's file naming for each (int8 variants,
//! NNEF graphs fixed to one padded size).

use crate::error::{Error, Result};
use std::fmt;
use std::str::FromStr;

/// Arithmetic precision of the graph runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Precision {
    /// The bundle's f32 graphs (the reference).
    #[default]
    F32,
    /// The aggregator graphs converted to f16 by tract's `f32_to_f16`, the final 1-channel head
    /// kept in f32 (it turns features into logits; in f16 it cost ~1.3 px, DESIGN §8). Native only
    /// on ARM cores with FP16 arithmetic; emulated (very slowly) elsewhere.
    F16,
    /// The bundle's int8 (`QLinearConv`) graph variants (`*.int8.onnx`); a graph without one
    /// runs its f32 file (the reference bundle ships int8 aggregators and an f32 encoder).
    Int8,
}

impl Precision {
    /// Every precision, in the order `f32, f16, int8`.
    pub const ALL: [Precision; 3] = [Precision::F32, Precision::F16, Precision::Int8];

    /// The command-line name.
    pub fn name(self) -> &'static str {
        match self {
            Precision::F32 => "f32",
            Precision::F16 => "f16",
            Precision::Int8 => "int8",
        }
    }
}

impl fmt::Display for Precision {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Precision {
    type Err = Error;
    fn from_str(s: &str) -> Result<Precision> {
        Precision::ALL
            .into_iter()
            .find(|p| p.name() == s)
            .ok_or_else(|| Error::Input(format!("unknown precision `{s}` (f32, f16 or int8)")))
    }
}

/// The file of a graph's int8 variant: `encoder.onnx` → `encoder.int8.onnx`.
pub fn int8_file(file: &str) -> String {
    for ext in [NNEF_EXT, ".onnx"] {
        if let Some(stem) = file.strip_suffix(ext) {
            return format!("{stem}.int8{ext}");
        }
    }
    format!("{file}.int8")
}

/// File extension of NNEF graphs.
pub const NNEF_EXT: &str = ".nnef.tgz";

/// The file of an NNEF graph fixed to padded size `w × h`: `encoder.nnef.tgz` →
/// `encoder.640x480.nnef.tgz`.
pub fn sized_file(file: &str, w: usize, h: usize) -> String {
    let stem = file.strip_suffix(NNEF_EXT).unwrap_or(file);
    format!("{stem}.{w}x{h}{NNEF_EXT}")
}
