//! Fuzz targets for every parser of `dv` that takes bytes from a user: each function takes
//! arbitrary bytes, must return (an `Err` is fine) and never panic, hang or allocate without
//! bound. The same functions run under libFuzzer (`libfuzzer/`, coverage-guided, stable Rust
//! with `cargo fuzz run --sanitizer none`) and under this crate's own mutation runner
//! (`dv-fuzz`, no instrumentation: CI's brief runs and the replay of the corpora).
//!
//! ```
//! // A PFM short of its data is refused, not a panic.
//! assert_eq!(dv_fuzz::run("pfm", b"Pf\n1 1\n-1.0\n"), Ok(false));
//! ```

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::OnceLock;

/// The targets, by name.
pub const TARGETS: [&str; 7] = [
    "pfm",
    "image",
    "disparity",
    "calibration",
    "bundle_archive",
    "bundle_manifest",
    "graph",
];

/// Runs target `name` on `data`: whether the parser accepted it; `Err` only for an unknown
/// name.
pub fn run(name: &str, data: &[u8]) -> Result<bool, String> {
    Ok(match name {
        "pfm" => pfm(data),
        "image" => image(data),
        "disparity" => disparity(data),
        "calibration" => calibration(data),
        "bundle_archive" => bundle_archive(data),
        "bundle_manifest" => bundle_manifest(data),
        "graph" => graph(data),
        _ => return Err(format!("unknown target `{name}` (targets: {})", TARGETS.join(", "))),
    })
}

/// `dv`'s PFM reader (disparities and ground truth).
pub fn pfm(data: &[u8]) -> bool {
    dv_cli::io::parse_pfm(data).is_ok()
}

/// The extension a file of these bytes is given: the first byte picks one, so that the format
/// hint from a file name (used where the content says nothing) is fuzzed too.
fn name_for(data: &[u8]) -> &'static Path {
    const NAMES: [&str; 6] = ["in.png", "in.jpg", "in.ppm", "in.pgm", "in.pfm", "in"];
    Path::new(NAMES[usize::from(data.first().copied().unwrap_or(0)) % NAMES.len()])
}

/// `dv`'s image decode path (PNG 8/16-bit, JPEG, PPM, PGM) through its own wrapper, with its
/// size and allocation limits.
pub fn image(data: &[u8]) -> bool {
    dv_cli::io::parse_rgb(name_for(data), data).is_ok()
}

/// `dv`'s disparity reader: PFM, or a KITTI 16-bit PNG (ground truth).
pub fn disparity(data: &[u8]) -> bool {
    dv_cli::io::parse_disparity(name_for(data), data).is_ok()
}

/// `dv`'s calibration reader (stereodemo JSON, OpenCV FileStorage YAML / XML).
pub fn calibration(data: &[u8]) -> bool {
    let text = String::from_utf8_lossy(data);
    dv_cli::metric::parse(Path::new("rig.yml"), &text, 1.0).is_ok()
}

/// A bundle archive (`.tar` or `.tar.gz`): entries, names, links, sizes, inflation, and then
/// the whole manifest validation.
pub fn bundle_archive(data: &[u8]) -> bool {
    dv_tract::Bundle::from_bytes(data).is_ok()
}

/// The shipped bundle's files (`models/bundle`), read once.
fn shipped() -> &'static BTreeMap<String, Vec<u8>> {
    static FILES: OnceLock<BTreeMap<String, Vec<u8>>> = OnceLock::new();
    FILES.get_or_init(|| {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models/bundle");
        let mut files = BTreeMap::new();
        for entry in std::fs::read_dir(&dir).into_iter().flatten().flatten() {
            if let (Some(name), Ok(bytes)) = (entry.file_name().to_str(), std::fs::read(entry.path())) {
                files.insert(name.to_string(), bytes);
            }
        }
        files
    })
}

/// The shipped bundle with `model.toml` (formats, sizes, presets, checksums) replaced by `data`
/// and, when it names one, its `b(t)` table checked against the shipped `time_bias.bin`.
pub fn bundle_manifest(data: &[u8]) -> bool {
    let mut files = shipped().clone();
    files.insert("model.toml".into(), data.to_vec());
    dv_tract::Bundle::from_files(files).is_ok()
}

/// The shipped bundle with its base aggregator graph replaced by `data` (its checksum
/// updated), then the pipeline built: the graph is parsed by tract and its interface checked
/// against `model.toml` by `dv-tract`.
pub fn graph(data: &[u8]) -> bool {
    let mut files = shipped().clone();
    let Some(toml) = files.get("model.toml").and_then(|t| std::str::from_utf8(t).ok()) else {
        return false;
    };
    let Some(old) = files.get("base_aggregator.onnx") else {
        return false;
    };
    let (old_sum, new_sum) = (sha256_hex(old), sha256_hex(data));
    let toml = toml.replace(&old_sum, &new_sum);
    files.insert("model.toml".into(), toml.into_bytes());
    files.insert("base_aggregator.onnx".into(), data.to_vec());
    dv_tract::Bundle::from_files(files)
        .and_then(|bundle| dv_tract::Pipeline::new(bundle, dv_tract::Options::default()))
        .is_ok()
}

/// Lower-case hex SHA-256, as `model.toml` writes it.
fn sha256_hex(data: &[u8]) -> String {
    dv_tract::bundle::sha256_hex(data)
}
