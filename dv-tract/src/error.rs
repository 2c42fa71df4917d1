//! The runtime's errors: each names the file or input at fault and what is wrong with it.

use std::path::PathBuf;

/// Everything `dv-tract` can refuse.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A file could not be read.
    #[error("cannot read {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
    /// A file the manifest names is not in the bundle.
    #[error("bundle has no file `{0}`")]
    MissingFile(String),
    /// `model.toml` is not valid TOML or misses a field.
    #[error("model.toml: {0}")]
    Manifest(String),
    /// The bundle's `format` is not one this runtime reads.
    #[error("model.toml: unsupported bundle format {0} (this runtime reads format 1)")]
    UnsupportedFormat(i64),
    /// A file's SHA-256 differs from the manifest's.
    #[error("checksum mismatch for `{file}`: manifest says {expected}, file has {actual}")]
    Checksum {
        /// The file.
        file: String,
        /// The manifest's digest.
        expected: String,
        /// The file's digest.
        actual: String,
    },
    /// Sizes in the manifest contradict each other or this runtime.
    #[error("model.toml: {0}")]
    Inconsistent(String),
    /// The time-bias table has the wrong size or non-finite values.
    #[error("time bias `{file}`: {message}")]
    TimeBias {
        /// The file.
        file: String,
        /// What is wrong.
        message: String,
    },
    /// A graph failed to load, to plan or to run.
    #[error("graph `{file}`: {message}")]
    Graph {
        /// The graph file.
        file: String,
        /// tract's error chain.
        message: String,
    },
    /// A graph's inputs or outputs are not what the manifest promises.
    #[error("graph `{file}`: {message}")]
    Interface {
        /// The graph file.
        file: String,
        /// What differs.
        message: String,
    },
    /// The input images cannot be processed (sizes, channels, values).
    #[error("input: {0}")]
    Input(String),
    /// Processing this size would need more memory than the configured limit.
    #[error("a {width}x{height} frame needs about {needed_mb} MB, over the limit of {limit_mb} MB")]
    MemoryLimit {
        /// Padded width.
        width: usize,
        /// Padded height.
        height: usize,
        /// Estimated need.
        needed_mb: usize,
        /// Configured limit.
        limit_mb: usize,
    },
    /// An archive could not be unpacked.
    #[error("archive: {0}")]
    Archive(String),
    /// The sampler refused (configuration, sizes, non-finite cost).
    #[error("sampler: {0}")]
    Core(#[from] dv_core::Error),
}

/// The runtime's result type.
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// Wraps a tract error with the graph it came from (the whole chain, one line).
pub(crate) fn graph_err(file: &str, e: impl std::fmt::Display) -> Error {
    Error::Graph {
        file: file.to_string(),
        message: format!("{e:#}"),
    }
}

/// Runs `f`, a third-party parser, with its panic caught (`None`) and unprinted: some panic on
/// malformed input (tract-onnx 0.23.10's graph reader, zune-jpeg 0.5.15's decoder under
/// overflow checks: both found by `tests/fuzz`), and a bad file must be one printable error
/// line, not a crash. The panic hook is silenced for the call (a panic on another thread
/// meanwhile goes unprinted). Builds with `panic = "abort"` cannot catch one.
pub fn catch_panic<T>(f: impl FnOnce() -> T) -> Option<T> {
    let hook = std::panic::take_hook();
    std::panic::set_hook(Box::new(|_| {}));
    let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(f));
    std::panic::set_hook(hook);
    r.ok()
}
