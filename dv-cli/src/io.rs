//! Files in and out (DESIGN §6): images, PFM and KITTI-PNG disparities, and atomic writes that
//! never leave a half-written file and never replace an input.

use anyhow::{anyhow, bail, Context, Result};
use std::io::Write;
use std::path::{Path, PathBuf};

/// Largest accepted image side: the runtime's.
pub const MAX_SIDE: u32 = dv_tract::pipeline::MAX_SIDE as u32;

/// An RGB8 image, interleaved.
#[derive(Debug, Clone)]
pub struct Rgb {
    /// Columns.
    pub width: usize,
    /// Rows.
    pub height: usize,
    /// `width·height·3` bytes.
    pub data: Vec<u8>,
}

/// A single-channel float map (disparity, uncertainty); non-finite = unknown.
#[derive(Debug, Clone)]
pub struct Map {
    /// Columns.
    pub width: usize,
    /// Rows.
    pub height: usize,
    /// Row-major, top row first.
    pub data: Vec<f32>,
}

impl Map {
    /// A `width × height` map.
    pub fn new(width: usize, height: usize, data: Vec<f32>) -> Map {
        Map { width, height, data }
    }
}

fn limits() -> image::Limits {
    let mut l = image::Limits::default();
    l.max_image_width = Some(MAX_SIDE);
    l.max_image_height = Some(MAX_SIDE);
    l.max_alloc = Some(1 << 30);
    l
}

/// Decodes an image file's bytes: its format from its content, else from `path`'s extension;
/// sides above [`MAX_SIDE`] and decodes above 1 GiB refused before they are allocated.
fn decode(path: &Path, bytes: &[u8]) -> Result<image::DynamicImage> {
    let mut reader = image::ImageReader::new(std::io::Cursor::new(bytes));
    if let Ok(f) = image::ImageFormat::from_path(path) {
        reader.set_format(f);
    }
    let mut reader = reader
        .with_guessed_format()
        .with_context(|| format!("cannot read {}", path.display()))?;
    if reader.format().is_none() {
        bail!("{}: not a PNG, JPEG, PPM or PGM image", path.display());
    }
    reader.limits(limits());
    // A decoder that panics on a malformed file (`dv_tract::error::catch_panic`) fails it.
    dv_tract::error::catch_panic(|| reader.decode())
        .ok_or_else(|| anyhow!("{}: cannot decode image (malformed)", path.display()))?
        .with_context(|| format!("{}: cannot decode image", path.display()))
}

/// Reads a PNG / JPEG / PPM / PGM as RGB8 (grayscale replicated, alpha dropped, 16-bit scaled).
pub fn read_rgb(path: &Path) -> Result<Rgb> {
    let bytes = std::fs::read(path).with_context(|| format!("cannot open {}", path.display()))?;
    parse_rgb(path, &bytes)
}

/// [`read_rgb`] on a file's bytes (`path` names it in errors and hints its format).
pub fn parse_rgb(path: &Path, bytes: &[u8]) -> Result<Rgb> {
    let img = decode(path, bytes)?.to_rgb8();
    Ok(Rgb {
        width: img.width() as usize,
        height: img.height() as usize,
        data: img.into_raw(),
    })
}

/// Reads a ground-truth or predicted disparity: PFM (any scale/endianness, `inf` unknown) or a
/// KITTI 16-bit PNG (`value / 256`, 0 unknown → NaN).
pub fn read_disparity(path: &Path) -> Result<Map> {
    let bytes = std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
    parse_disparity(path, &bytes)
}

/// [`read_disparity`] on a file's bytes (`path` names it in errors and hints its format).
pub fn parse_disparity(path: &Path, bytes: &[u8]) -> Result<Map> {
    if bytes.starts_with(b"P") && (bytes.get(1) == Some(&b'f') || bytes.get(1) == Some(&b'F')) {
        return parse_pfm(bytes).with_context(|| format!("{}: bad PFM", path.display()));
    }
    let img = decode(path, bytes)?;
    let img = match img {
        image::DynamicImage::ImageLuma16(g) => g,
        _ => bail!("{}: a disparity PNG must be 16-bit grayscale (KITTI)", path.display()),
    };
    let (w, h) = (img.width() as usize, img.height() as usize);
    let data = img
        .into_raw()
        .into_iter()
        .map(|v| if v == 0 { f32::NAN } else { v as f32 / 256.0 })
        .collect();
    Ok(Map {
        width: w,
        height: h,
        data,
    })
}

/// Parses PFM bytes (`Pf` one channel, `PF` three: the first is used).
pub fn parse_pfm(bytes: &[u8]) -> Result<Map> {
    // Header: three whitespace-separated tokens after the magic, then one whitespace byte.
    let mut pos = 0;
    let mut token = || -> Result<&[u8]> {
        while pos < bytes.len() && bytes[pos].is_ascii_whitespace() {
            pos += 1;
        }
        let start = pos;
        while pos < bytes.len() && !bytes[pos].is_ascii_whitespace() {
            pos += 1;
        }
        if start == pos || pos - start > 32 {
            bail!("truncated header");
        }
        Ok(&bytes[start..pos])
    };
    let channels = match token()? {
        b"Pf" => 1,
        b"PF" => 3,
        _ => bail!("not a PFM file"),
    };
    let num = |t: &[u8]| std::str::from_utf8(t).ok().map(str::trim).map(str::to_string);
    let w: usize = num(token()?)
        .and_then(|s| s.parse().ok())
        .ok_or_else(|| anyhow!("bad width"))?;
    let h: usize = num(token()?)
        .and_then(|s| s.parse().ok())
        .ok_or_else(|| anyhow!("bad height"))?;
    let scale: f32 = num(token()?)
        .and_then(|s| s.parse().ok())
        .ok_or_else(|| anyhow!("bad scale"))?;
    if w == 0 || h == 0 || w > MAX_SIDE as usize || h > MAX_SIDE as usize {
        bail!("size {w}x{h} is outside 1..={MAX_SIDE}");
    }
    if scale == 0.0 || !scale.is_finite() {
        bail!("scale must be a non-zero number");
    }
    pos += 1; // the single whitespace byte ending the header
    let need = w * h * channels * 4;
    let body = bytes.get(pos..).unwrap_or(&[]);
    if body.len() < need {
        bail!(
            "truncated: {} data bytes, {need} expected for {w}x{h}x{channels}",
            body.len()
        );
    }
    let little = scale < 0.0;
    let mut data = vec![0.0f32; w * h];
    for y in 0..h {
        // PFM rows run bottom to top.
        let row = &body[(h - 1 - y) * w * channels * 4..];
        for x in 0..w {
            let b: [u8; 4] = row[x * channels * 4..][..4].try_into().unwrap_or([0; 4]);
            data[y * w + x] = if little {
                f32::from_le_bytes(b)
            } else {
                f32::from_be_bytes(b)
            };
        }
    }
    Ok(Map {
        width: w,
        height: h,
        data,
    })
}

/// PFM bytes of a map (one channel, little-endian, rows bottom to top; NaN written as `inf`).
pub fn pfm_bytes(m: &Map) -> Vec<u8> {
    let mut out = format!("Pf\n{} {}\n-1\n", m.width, m.height).into_bytes();
    out.reserve(m.data.len() * 4);
    for y in (0..m.height).rev() {
        for &v in &m.data[y * m.width..(y + 1) * m.width] {
            let v = if v.is_nan() { f32::INFINITY } else { v };
            out.extend_from_slice(&v.to_le_bytes());
        }
    }
    out
}

/// PNG bytes of an image (RGB8 or 16-bit gray).
fn png_bytes(img: impl Into<image::DynamicImage>) -> Result<Vec<u8>> {
    let mut out = std::io::Cursor::new(Vec::new());
    img.into()
        .write_to(&mut out, image::ImageFormat::Png)
        .context("cannot encode PNG")?;
    Ok(out.into_inner())
}

/// KITTI 16-bit PNG bytes (`round(d·256)`, 0 for unknown or ≤ 0; saturates at 255.99 px).
pub fn kitti_png_bytes(m: &Map) -> Result<Vec<u8>> {
    let px: Vec<u16> = m
        .data
        .iter()
        .map(|&d| {
            if d.is_finite() && d > 0.0 {
                (d * 256.0).round().clamp(1.0, 65535.0) as u16
            } else {
                0
            }
        })
        .collect();
    gray16_png_bytes(m.width, m.height, px)
}

/// 16-bit grey PNG bytes.
pub fn gray16_png_bytes(width: usize, height: usize, px: Vec<u16>) -> Result<Vec<u8>> {
    let img = image::ImageBuffer::<image::Luma<u16>, _>::from_raw(width as u32, height as u32, px)
        .ok_or_else(|| anyhow!("map size mismatch"))?;
    png_bytes(img)
}

/// RGB8 PNG bytes.
pub fn rgb_png_bytes(width: usize, height: usize, rgb: Vec<u8>) -> Result<Vec<u8>> {
    let img =
        image::RgbImage::from_raw(width as u32, height as u32, rgb).ok_or_else(|| anyhow!("image size mismatch"))?;
    png_bytes(img)
}

/// Checks that `path` names a disparity format: `.pfm` (float) or `.png` (KITTI 16-bit).
pub fn check_disparity_path(path: &Path) -> Result<()> {
    match extension(path).as_deref() {
        Some("pfm" | "png") => Ok(()),
        _ => bail!(
            "{}: unknown output format (use .pfm for float or .png for KITTI 16-bit)",
            path.display()
        ),
    }
}

/// The bytes of `m` in the format `path`'s extension names (see [`check_disparity_path`]).
pub fn disparity_bytes(path: &Path, m: &Map) -> Result<Vec<u8>> {
    check_disparity_path(path)?;
    if extension(path).as_deref() == Some("pfm") {
        Ok(pfm_bytes(m))
    } else {
        kitti_png_bytes(m)
    }
}

fn extension(path: &Path) -> Option<String> {
    path.extension().and_then(|e| e.to_str()).map(str::to_ascii_lowercase)
}

/// Staged temporaries not yet renamed into place. The signal cleanup ([`remove_staged`])
/// takes this lock, so a commit in progress finishes before it: a frame's outputs are all
/// written or none.
static STAGED: std::sync::Mutex<Vec<PathBuf>> = std::sync::Mutex::new(Vec::new());

fn staged() -> std::sync::MutexGuard<'static, Vec<PathBuf>> {
    STAGED.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
}

/// Removes every staged temporary (run on SIGINT, SIGTERM or SIGHUP before the process exits
/// with 130, `signals.rs`).
pub fn remove_staged() {
    let v = staged();
    for p in v.iter() {
        let _ = std::fs::remove_file(p);
    }
    eprintln!("dv: interrupted: no output written");
}

/// The temporaries' prefix: `.dv-<pid>-`, so a later run knows whether their writer still lives.
fn staging_prefix() -> String {
    format!(".dv-{}-", std::process::id())
}

/// A temporary file in `dir`, named `.dv-<pid>-*` (recognisable if a killed run leaves one),
/// created with mode `0666` less the umask, as any tool's output is (not the `0600` of a
/// private temp).
fn staging_file(dir: &Path) -> std::io::Result<tempfile::NamedTempFile> {
    let mut b = tempfile::Builder::new();
    let prefix = staging_prefix();
    b.prefix(&prefix);
    #[cfg(unix)]
    b.permissions(std::os::unix::fs::PermissionsExt::from_mode(0o666));
    b.tempfile_in(dir)
}

/// Removes temporaries in `dir` that a killed run left (`.dv-<pid>-*` whose process is gone).
/// Only where `/proc` tells which processes live.
/// Once per folder and process: a sequence checks its folders every frame.
fn sweep_stale(dir: &Path) {
    static SWEPT: std::sync::Mutex<Vec<PathBuf>> = std::sync::Mutex::new(Vec::new());
    {
        let mut swept = SWEPT.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
        if swept.iter().any(|d| d == dir) {
            return;
        }
        swept.push(dir.to_path_buf());
    }
    if !Path::new("/proc/self").exists() {
        return;
    }
    let Ok(entries) = std::fs::read_dir(dir) else { return };
    for e in entries.flatten() {
        let name = e.file_name();
        let Some(rest) = name.to_str().and_then(|n| n.strip_prefix(".dv-")) else {
            continue;
        };
        let Some(pid) = rest.split('-').next().and_then(|p| p.parse::<u32>().ok()) else {
            continue;
        };
        if !Path::new(&format!("/proc/{pid}")).exists() && e.file_type().is_ok_and(|t| t.is_file()) {
            let _ = std::fs::remove_file(e.path());
        }
    }
}

/// Outputs of one command, checked before any work and written atomically at the end.
#[derive(Debug, Default)]
pub struct Outputs {
    inputs: Vec<PathBuf>,
    pending: Vec<(PathBuf, tempfile::NamedTempFile)>,
}

impl Outputs {
    /// Outputs that must never replace any of `inputs`.
    pub fn new(inputs: &[&Path]) -> Outputs {
        Outputs {
            inputs: inputs.iter().map(|p| p.to_path_buf()).collect(),
            pending: Vec::new(),
        }
    }

    /// Checks that `path` can be written and is not an input (nor another output): call for
    /// every output before the work starts, so a bad path fails fast.
    pub fn check(&self, path: &Path, others: &[&Path]) -> Result<()> {
        let same = |a: &Path, b: &Path| match (a.canonicalize(), b.canonicalize()) {
            (Ok(x), Ok(y)) => x == y,
            _ => a == b,
        };
        for input in &self.inputs {
            if same(path, input) {
                bail!("{}: refusing to overwrite an input", path.display());
            }
        }
        if others.iter().filter(|o| same(path, o)).count() > 1 {
            bail!("{}: named for two outputs", path.display());
        }
        if path.is_dir() {
            bail!("{}: is a directory", path.display());
        }
        match std::fs::symlink_metadata(path) {
            Ok(m) if m.file_type().is_symlink() && !path.exists() => {
                bail!("{}: is a dangling symbolic link", path.display());
            }
            // A device, a pipe or a socket would be replaced by the rename, not written.
            Ok(_) if path.exists() && !path.is_file() => {
                bail!("{}: is not a regular file", path.display());
            }
            _ => {}
        }
        let dir = parent(path);
        if !dir.is_dir() {
            bail!("{}: folder {} does not exist", path.display(), dir.display());
        }
        sweep_stale(dir);
        // Probe writability now rather than after a long run.
        staging_file(dir).with_context(|| format!("{}: folder is not writable", path.display()))?;
        Ok(())
    }

    /// Stages `bytes` for `path` in a temporary file next to it.
    pub fn stage(&mut self, path: &Path, bytes: &[u8]) -> Result<()> {
        // A symbolic link is written through: its target is replaced, not the link.
        let path = &std::fs::canonicalize(path).unwrap_or_else(|_| path.to_path_buf());
        let mut tmp = {
            let mut v = staged();
            let tmp = staging_file(parent(path)).with_context(|| format!("cannot write next to {}", path.display()))?;
            v.push(tmp.path().to_path_buf());
            tmp
        };
        tmp.write_all(bytes)
            .and_then(|_| tmp.flush())
            .with_context(|| format!("cannot write {}", path.display()))?;
        self.pending.push((path.to_path_buf(), tmp));
        Ok(())
    }

    /// Renames every staged file into place (temporary files vanish if anything failed before).
    pub fn commit(mut self) -> Result<()> {
        let mut v = staged();
        for (path, tmp) in std::mem::take(&mut self.pending) {
            let t = tmp.path().to_path_buf();
            v.retain(|p| *p != t);
            tmp.persist(&path)
                .map_err(|e| anyhow!("cannot write {}: {}", path.display(), e.error))?;
        }
        Ok(())
    }
}

impl Drop for Outputs {
    /// Uncommitted temporaries delete themselves; they leave the registry too.
    fn drop(&mut self) {
        if self.pending.is_empty() {
            return;
        }
        let mut v = staged();
        for (_, tmp) in &self.pending {
            v.retain(|p| p != tmp.path());
        }
    }
}

fn parent(path: &Path) -> &Path {
    match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pfm_round_trip_keeps_values_and_unknowns() {
        let m = Map {
            width: 3,
            height: 2,
            data: vec![0.5, 1.25, f32::NAN, 7.0, 100.0, 0.0],
        };
        let back = parse_pfm(&pfm_bytes(&m)).unwrap();
        assert_eq!((back.width, back.height), (3, 2));
        assert_eq!(back.data[..2], [0.5, 1.25]);
        assert!(back.data[2].is_infinite()); // unknown is written as inf (DESIGN §6)
        assert_eq!(back.data[3..], [7.0, 100.0, 0.0]);
    }

    #[test]
    fn pfm_big_endian_and_three_channels() {
        let mut b = b"PF\n2 1\n1.0\n".to_vec();
        for v in [1.0f32, 9.0, 9.0, 2.0, 9.0, 9.0] {
            b.extend_from_slice(&v.to_be_bytes());
        }
        assert_eq!(parse_pfm(&b).unwrap().data, vec![1.0, 2.0]);
    }

    #[test]
    fn pfm_rejects_bad_headers_and_truncation() {
        for bad in [
            &b"P5\n1 1\n-1\n"[..],
            b"Pf\n0 1\n-1\n",
            b"Pf\n2 2\n-1\n\0\0\0\0",
            b"Pf\n2",
            b"Pf\n1 1\n0\n\0\0\0\0",
        ] {
            assert!(parse_pfm(bad).is_err(), "{:?}", String::from_utf8_lossy(bad));
        }
    }
}
