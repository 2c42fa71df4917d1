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

use dv_tract::bundle::sha256_hex;
use std::collections::BTreeMap;
use std::path::Path;
use std::sync::OnceLock;

/// The targets, by name.
pub const TARGETS: [&str; 8] = [
    "pfm",
    "image",
    "disparity",
    "calibration",
    "bundle_archive",
    "bundle_manifest",
    "graph",
    "nnef_graph",
];

/// The files of `dir` (a corpus or regression folder), sorted; none when it does not exist.
pub fn files(dir: &Path) -> Vec<std::path::PathBuf> {
    let mut v: Vec<_> = std::fs::read_dir(dir)
        .into_iter()
        .flatten()
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.is_file())
        .collect();
    v.sort();
    v
}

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
        "nnef_graph" => nnef_graph(data),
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

/// The files of the shipped bundle `models/<dir>` whose names pass `keep`.
fn read_bundle(dir: &str, keep: impl Fn(&str) -> bool) -> BTreeMap<String, Vec<u8>> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models").join(dir);
    let mut files = BTreeMap::new();
    for entry in std::fs::read_dir(&dir).into_iter().flatten().flatten() {
        if let (Some(name), Ok(bytes)) = (entry.file_name().to_str(), std::fs::read(entry.path())) {
            if keep(name) {
                files.insert(name.to_string(), bytes);
            }
        }
    }
    files
}

/// The shipped bundle's files (`models/bundle`), read once.
fn shipped() -> &'static BTreeMap<String, Vec<u8>> {
    static FILES: OnceLock<BTreeMap<String, Vec<u8>>> = OnceLock::new();
    FILES.get_or_init(|| read_bundle("bundle", |_| true))
}

/// A shipped bundle with one graph file to replace, read once: its other files, its
/// `model.toml` text, and the name and shipped checksum of that graph file.
struct Host {
    files: BTreeMap<String, Vec<u8>>,
    toml: String,
    graph: &'static str,
    sum: String,
}

impl Host {
    /// `files` less `model.toml` and `graph`, which must both be there (else an empty host,
    /// which every input fails).
    fn new(mut files: BTreeMap<String, Vec<u8>>, graph: &'static str) -> Host {
        let toml = files.remove("model.toml").unwrap_or_default();
        let sum = files.remove(graph).map(|g| sha256_hex(&g)).unwrap_or_default();
        Host {
            files,
            toml: String::from_utf8_lossy(&toml).into_owned(),
            graph,
            sum,
        }
    }

    /// Whether the bundle with `bytes` as its graph file (the checksum updated) builds a
    /// pipeline: tract parses every graph, `dv-tract` checks their interfaces.
    fn pipeline_with(&self, bytes: Vec<u8>) -> bool {
        let mut files = self.files.clone();
        let toml = self.toml.replace(&self.sum, &sha256_hex(&bytes));
        files.insert("model.toml".into(), toml.into_bytes());
        files.insert(self.graph.into(), bytes);
        dv_tract::Bundle::from_files(files)
            .and_then(|bundle| dv_tract::Pipeline::new(bundle, dv_tract::Options::default()))
            .is_ok()
    }
}

/// An archive's entries: names and contents.
type Entries = Vec<(String, Vec<u8>)>;

/// The NNEF base aggregator that [`nnef_graph`] rewrites.
const BASE_NNEF: &str = "base_aggregator.320x128.nnef.tgz";

/// The shipped NNEF bundle (`models/bundle-nnef`) cut to its 320×128 graphs (three to parse
/// a run, not nine), and the entries of its base aggregator's archive.
fn shipped_nnef() -> &'static (Host, Entries) {
    static PARTS: OnceLock<(Host, Entries)> = OnceLock::new();
    PARTS.get_or_init(|| {
        let files = read_bundle("bundle-nnef", |n| !n.ends_with(".nnef.tgz") || n.contains(".320x128."));
        let mut entries = Vec::new();
        if let Some(tgz) = files.get(BASE_NNEF) {
            let mut ar = tar::Archive::new(flate2::read::GzDecoder::new(tgz.as_slice()));
            for mut e in ar.entries().into_iter().flatten().flatten() {
                let name = e.path().map(|p| p.to_string_lossy().into_owned()).unwrap_or_default();
                let mut data = Vec::new();
                if std::io::Read::read_to_end(&mut e, &mut data).is_ok() {
                    entries.push((name, data));
                }
            }
        }
        let mut host = Host::new(files, BASE_NNEF);
        host.toml = host
            .toml
            .replace("sizes = [[320, 128], [640, 480], [1280, 720]]", "sizes = [[320, 128]]");
        (host, entries)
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
    static HOST: OnceLock<Host> = OnceLock::new();
    HOST.get_or_init(|| Host::new(shipped().clone(), "base_aggregator.onnx"))
        .pipeline_with(data.to_vec())
}

/// The shipped NNEF bundle (320×128 graphs) with its base aggregator's `graph.nnef` text
/// replaced by `data` (the archive rebuilt, its checksum updated), through `Pipeline::new`:
/// tract-nnef parses it, `dv-tract` checks its interface.
pub fn nnef_graph(data: &[u8]) -> bool {
    let (host, entries) = shipped_nnef();
    let mut tarred = tar::Builder::new(Vec::new());
    for (name, bytes) in entries {
        let body: &[u8] = if name.ends_with("graph.nnef") { data } else { bytes };
        let mut header = tar::Header::new_ustar();
        header.set_size(body.len() as u64);
        header.set_mode(0o644);
        header.set_cksum();
        if tarred.append_data(&mut header, name, body).is_err() {
            return false;
        }
    }
    let Ok(tarred) = tarred.into_inner() else { return false };
    let mut gz = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::none());
    if std::io::Write::write_all(&mut gz, &tarred).is_err() {
        return false;
    }
    gz.finish().is_ok_and(|tgz| host.pipeline_with(tgz))
}
