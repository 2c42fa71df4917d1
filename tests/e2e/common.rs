//! Helpers of the end-to-end tests: running the built `dv`, the test data, and the checks every
//! bad-input case shares.
#![allow(dead_code)]

pub use dv_tests::{bundle_dir, read_pfm, root};
use dv_tract::dv_core::Config;
use dv_tract::{Bundle, Image, Options, Pipeline};
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

pub fn dv(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_dv"))
        .args(args)
        .output()
        .expect("run dv")
}

pub fn ok(args: &[&str]) -> Output {
    let o = dv(args);
    assert!(
        o.status.success(),
        "dv {args:?} failed ({:?}):\n{}",
        o.status.code(),
        String::from_utf8_lossy(&o.stderr)
    );
    o
}

pub fn synthetic() -> PathBuf {
    root().join("tests/data/synthetic")
}

pub fn frame(i: usize) -> (PathBuf, PathBuf, PathBuf) {
    let d = synthetic().join(format!("{i:04}"));
    (d.join("left.png"), d.join("right.png"), d.join("disp.pfm"))
}

pub fn s(p: &Path) -> &str {
    p.to_str().expect("utf-8 path")
}

pub fn rgb(p: &Path) -> (usize, usize, Vec<u8>) {
    let im = image::open(p).expect("image").to_rgb8();
    (im.width() as usize, im.height() as usize, im.into_raw())
}

/// The shipped bundle's default method name and sampler configuration (what `dv` runs
/// without `--preset`).
pub fn default_method() -> (String, Config) {
    let b = Bundle::load(bundle_dir()).expect("bundle");
    (b.default_name(), b.default_config())
}

/// `dv-tract` run directly on a pair (the reference the binary must equal).
pub fn direct(left: &Path, right: &Path, config: Option<Config>, seed: u64) -> Vec<f32> {
    let bundle = Bundle::load(bundle_dir()).expect("bundle");
    let mut p = Pipeline::new(bundle, Options::default()).expect("pipeline");
    let ((w, h, l), (_, _, r)) = (rgb(left), rgb(right));
    let (li, ri) = (Image::new(w, h, &l), Image::new(w, h, &r));
    match config {
        None => p.run_base(&li, &ri).expect("base").disparity,
        Some(c) => p.run(&li, &ri, &c, seed).expect("run").disparity,
    }
}

/// A real OAK-D pair of the stereodemo data (tests/data/oakd, MIT).
pub fn oakd(name: &str) -> (PathBuf, PathBuf) {
    let d = root().join("tests/data/oakd");
    (d.join(format!("{name}_left.png")), d.join(format!("{name}_right.png")))
}

/// Reads a binary little-endian PLY of `x y z` floats and `red green blue` bytes.
pub fn read_ply(p: &Path) -> Vec<([f32; 3], [u8; 3])> {
    let bytes = std::fs::read(p).unwrap();
    let end = bytes
        .windows(11)
        .position(|w| w == b"end_header\n")
        .expect("end_header")
        + 11;
    let head = String::from_utf8(bytes[..end].to_vec()).unwrap();
    assert!(head.starts_with("ply\nformat binary_little_endian 1.0\n"), "{head}");
    for prop in [
        "float x",
        "float y",
        "float z",
        "uchar red",
        "uchar green",
        "uchar blue",
    ] {
        assert!(head.contains(&format!("property {prop}\n")), "{head}");
    }
    let n: usize = head
        .lines()
        .find_map(|l| l.strip_prefix("element vertex "))
        .and_then(|v| v.parse().ok())
        .expect("vertex count");
    let body = &bytes[end..];
    assert_eq!(body.len(), n * 15, "the body holds exactly the declared vertices");
    body.chunks_exact(15)
        .map(|c| {
            let f = |o: usize| f32::from_le_bytes(c[o..o + 4].try_into().unwrap());
            ([f(0), f(4), f(8)], [c[12], c[13], c[14]])
        })
        .collect()
}

/// Runs a bad command line: it must fail with a clear one-line message, no panic, leave `out`
/// unwritten and every file it names (the inputs) as it was.
pub fn bad(args: &[&str], out: &Path, expect: &str) {
    let named: Vec<(&str, Vec<u8>)> = args
        .iter()
        .filter(|a| Path::new(a).is_file())
        .map(|a| (*a, std::fs::read(a).expect("read an input")))
        .collect();
    let o = dv(args);
    for (path, before) in &named {
        assert!(
            std::fs::read(path).ok().as_ref() == Some(before),
            "dv {args:?} changed {path}"
        );
    }
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "dv {args:?} succeeded");
    assert!(!err.contains("panicked"), "dv {args:?} panicked:\n{err}");
    assert!(
        err.to_lowercase().contains(&expect.to_lowercase()),
        "dv {args:?}: expected `{expect}` in:\n{err}"
    );
    assert!(
        err.chars().all(|c| c == '\n' || !c.is_control()) && !err.contains(char::REPLACEMENT_CHARACTER),
        "dv {args:?}: the error is not printable text:\n{err:?}"
    );
    let first = err.lines().next().unwrap_or("");
    assert!(
        first.starts_with("dv: error:") || first.starts_with("error:"),
        "dv {args:?}:\n{err}"
    );
    assert!(!out.exists(), "dv {args:?} left {}", out.display());
}
