//! Helpers for the cross-crate tests in `tests/tests/`: paths to the shipped bundle and the
//! parity fixtures, and a minimal `.npy` reader (little-endian f32, C order).

use std::path::PathBuf;

/// The repository root.
pub fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// The shipped reference bundle.
pub fn bundle_dir() -> PathBuf {
    root().join("models/bundle")
}

/// The parity fixtures written by `python -m models.fixtures`.
pub fn fixtures_dir() -> PathBuf {
    root().join("tests/fixtures")
}

/// Reads a little-endian f32 `.npy` file: (shape, data).
pub fn read_npy(name: &str) -> (Vec<usize>, Vec<f32>) {
    let path = fixtures_dir().join(format!("{name}.npy"));
    let bytes = std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    assert_eq!(&bytes[..6], b"\x93NUMPY", "{name}: not an npy file");
    let (hlen, start) = match bytes[6] {
        1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10),
        _ => (
            u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize,
            12,
        ),
    };
    let header = std::str::from_utf8(&bytes[start..start + hlen]).expect("npy header");
    assert!(
        header.contains("'descr': '<f4'"),
        "{name}: not little-endian f32: {header}"
    );
    assert!(header.contains("'fortran_order': False"), "{name}: not C order");
    let shape_txt = header
        .split("'shape': (")
        .nth(1)
        .and_then(|s| s.split(')').next())
        .expect("shape");
    let shape: Vec<usize> = shape_txt.split(',').filter_map(|s| s.trim().parse().ok()).collect();
    let data: Vec<f32> = bytes[start + hlen..]
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect();
    assert_eq!(data.len(), shape.iter().product::<usize>(), "{name}: size");
    (shape, data)
}

/// Max |a − b| over the range of `b` (the "relative to range" of the parity targets).
pub fn rel_to_range(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    let (lo, hi) = b
        .iter()
        .fold((f32::INFINITY, f32::NEG_INFINITY), |(l, h), &v| (l.min(v), h.max(v)));
    let max = a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0f32, f32::max);
    max / (hi - lo).max(1e-12)
}

/// Mean |a − b|.
pub fn mean_abs(a: &[f32], b: &[f32]) -> f64 {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).map(|(x, y)| (x - y).abs() as f64).sum::<f64>() / a.len() as f64
}

/// Reads a one-channel little-endian PFM (the files `dv` writes): (width, height, top-row-first
/// data). A reader of its own, so the tests do not trust the code they test.
pub fn read_pfm(path: &std::path::Path) -> (usize, usize, Vec<f32>) {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let mut parts = bytes.splitn(4, |b| *b == b'\n');
    let magic = parts.next().expect("magic");
    assert_eq!(magic, b"Pf", "{}: not a one-channel PFM", path.display());
    let dims = std::str::from_utf8(parts.next().expect("size")).expect("size");
    let mut it = dims.split_whitespace().map(|v| v.parse::<usize>().expect("size"));
    let (w, h) = (it.next().expect("width"), it.next().expect("height"));
    let scale: f32 = std::str::from_utf8(parts.next().expect("scale"))
        .expect("scale")
        .trim()
        .parse()
        .expect("scale");
    assert!(scale < 0.0, "expected little-endian");
    let body = parts.next().expect("data");
    assert_eq!(body.len(), w * h * 4, "{}: data size", path.display());
    let mut data = vec![0.0f32; w * h];
    for (i, c) in body.chunks_exact(4).enumerate() {
        let (y, x) = (h - 1 - i / w, i % w); // rows bottom to top
        data[y * w + x] = f32::from_le_bytes([c[0], c[1], c[2], c[3]]);
    }
    (w, h, data)
}
