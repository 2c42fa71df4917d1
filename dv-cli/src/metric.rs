//! Metric depth and point clouds from a disparity map and the rig's calibration.
//!
//! Depth is `Z = fx·B / (d + cx1 − cx0)` (metres): `fx` the rectified focal length in pixels,
//! `B` the baseline, `cx0` / `cx1` the principal points of the left and right rectified
//! views (OpenCV's `Q` matrix says the same). A point is `X = (u − cx0)·Z/fx`,
//! `Y = (v − cy)·Z/fy`, in the left camera's frame (x right, y down, z forward).

use anyhow::{anyhow, bail, Context, Result};
use std::path::{Path, PathBuf};

/// The rectified rig, lengths in metres.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Calib {
    /// Focal length along x (pixels).
    pub fx: f64,
    /// Focal length along y (pixels).
    pub fy: f64,
    /// Left principal point, x (pixels).
    pub cx0: f64,
    /// Right principal point, x (pixels).
    pub cx1: f64,
    /// Principal point, y (pixels).
    pub cy: f64,
    /// Baseline (metres).
    pub baseline: f64,
}

/// Calibration options of `dv infer`.
#[derive(clap::Args, Debug, Clone)]
pub struct CalibArgs {
    /// Rig calibration: stereodemo's JSON (fx, fy, cx0, cx1, cy, baseline_meters) or OpenCV
    /// FileStorage YAML/XML holding stereoRectify's P1 and P2, or Q
    #[arg(long, value_name = "FILE", conflicts_with_all = ["fx", "baseline"])]
    pub calib: Option<PathBuf>,
    /// Multiplies the calibration's baseline to give metres (OpenCV files use the length unit
    /// of their calibration target: 0.001 for millimetres)
    #[arg(long, value_name = "S", default_value_t = 1.0, requires = "calib")]
    pub baseline_scale: f64,
    /// Focal length in pixels, without a calibration file (principal point: the image centre)
    #[arg(long, value_name = "PX", requires = "baseline")]
    pub fx: Option<f64>,
    /// Baseline in metres, with --fx
    #[arg(long, value_name = "M", requires = "fx")]
    pub baseline: Option<f64>,
    /// Write depth: .pfm (metres) or .png (16-bit millimetres); 0 = unknown
    #[arg(long, value_name = "FILE")]
    pub depth: Option<PathBuf>,
    /// Write a point cloud: binary little-endian PLY, coloured from the left image, unknown
    /// pixels left out
    #[arg(long, value_name = "FILE.ply")]
    pub points: Option<PathBuf>,
    /// Leave pixels whose uncertainty is above this many pixels out of --depth and --points
    #[arg(long, value_name = "PX")]
    pub max_uncertainty: Option<f32>,
}

impl CalibArgs {
    /// Whether any metric output is asked for.
    pub fn wanted(&self) -> bool {
        self.depth.is_some() || self.points.is_some()
    }

    /// The calibration, or `None` when no metric output is asked for. Checked before any work.
    pub fn resolve(&self, width: usize, height: usize) -> Result<Option<Calib>> {
        if !self.wanted() {
            if self.calib.is_some() || self.fx.is_some() || self.max_uncertainty.is_some() {
                bail!("--calib, --fx and --max-uncertainty apply to --depth or --points");
            }
            return Ok(None);
        }
        if let Some(m) = self.max_uncertainty {
            if !(m.is_finite() && m > 0.0) {
                bail!("--max-uncertainty must be a positive number of pixels");
            }
        }
        if let Some(p) = &self.depth {
            match ext(p).as_deref() {
                Some("pfm" | "png") => {}
                _ => bail!(
                    "{}: depth is written as .pfm (metres) or .png (16-bit millimetres)",
                    p.display()
                ),
            }
        }
        if let Some(p) = &self.points {
            if ext(p).as_deref() != Some("ply") {
                bail!("{}: points are written as .ply", p.display());
            }
        }
        let c = match (&self.calib, self.fx, self.baseline) {
            (Some(path), _, _) => load(path, self.baseline_scale)?,
            (None, Some(fx), Some(b)) => {
                let (cx, cy) = (width as f64 / 2.0, height as f64 / 2.0);
                Calib {
                    fx,
                    fy: fx,
                    cx0: cx,
                    cx1: cx,
                    cy,
                    baseline: b,
                }
            }
            _ => bail!("--depth and --points need the rig: --calib FILE, or --fx PX --baseline M"),
        };
        let ok = |v: f64| v.is_finite() && v > 0.0;
        if !(ok(c.fx) && ok(c.fy) && ok(c.baseline) && c.cx0.is_finite() && c.cx1.is_finite() && c.cy.is_finite()) {
            bail!(
                "calibration: fx, fy and the baseline must be positive and every value finite (fx {}, fy {}, baseline {} m)",
                c.fx,
                c.fy,
                c.baseline
            );
        }
        Ok(Some(c))
    }
}

fn ext(p: &Path) -> Option<String> {
    p.extension().and_then(|e| e.to_str()).map(str::to_ascii_lowercase)
}

/// Reads a calibration file: stereodemo's JSON, or OpenCV FileStorage YAML or XML.
pub fn load(path: &Path, baseline_scale: f64) -> Result<Calib> {
    let text = std::fs::read_to_string(path).with_context(|| format!("cannot read calibration {}", path.display()))?;
    parse(path, &text, baseline_scale)
}

/// [`load`] on a calibration file's text (`path` names it in errors).
pub fn parse(path: &Path, text: &str, baseline_scale: f64) -> Result<Calib> {
    let at = |e: anyhow::Error| anyhow!("calibration {}: {e}", path.display());
    if !(baseline_scale.is_finite() && baseline_scale > 0.0) {
        bail!("--baseline-scale must be positive");
    }
    let t = text.trim_start();
    let mut c = if t.starts_with('{') {
        stereodemo(t).map_err(at)?
    } else if t.starts_with("%YAML") || t.starts_with("<?xml") || t.starts_with("<opencv_storage") {
        let m = |name: &str| opencv_matrix(t, name).map_err(at);
        match (m("P1"), m("P2")) {
            (Ok(p1), Ok(p2)) => from_projections(&p1, &p2).map_err(at)?,
            _ => from_q(&m("Q").map_err(|_| anyhow!("calibration {}: neither P1 and P2 nor Q found", path.display()))?)
                .map_err(at)?,
        }
    } else {
        bail!(
            "calibration {}: neither JSON nor OpenCV FileStorage (%YAML:1.0 or XML)",
            path.display()
        );
    };
    c.baseline *= baseline_scale;
    Ok(c)
}

/// stereodemo's `stereodemo_calibration.json`.
fn stereodemo(text: &str) -> Result<Calib> {
    let v: serde_json::Value = serde_json::from_str(text).map_err(|e| anyhow!("bad JSON: {e}"))?;
    let get = |k: &str| {
        v.get(k)
            .and_then(serde_json::Value::as_f64)
            .ok_or_else(|| anyhow!("no number `{k}`"))
    };
    let fx = get("fx")?;
    let cx0 = get("cx0")?;
    Ok(Calib {
        fx,
        fy: get("fy").unwrap_or(fx),
        cx0,
        cx1: get("cx1").unwrap_or(cx0),
        cy: get("cy")?,
        baseline: get("baseline_meters")?,
    })
}

/// From stereoRectify's projections: `P2[0][3] = −fx·B` (with `Tx = −B` for a left-right rig).
fn from_projections(p1: &Matrix, p2: &Matrix) -> Result<Calib> {
    if (p1.rows, p1.cols, p2.rows, p2.cols) != (3, 4, 3, 4) {
        bail!("P1 and P2 must be 3x4");
    }
    let fx = p1.at(0, 0);
    Ok(Calib {
        fx,
        fy: p1.at(1, 1),
        cx0: p1.at(0, 2),
        cx1: p2.at(0, 2),
        cy: p1.at(1, 2),
        baseline: (p2.at(0, 3) / p2.at(0, 0)).abs(),
    })
}

/// From stereoRectify's `Q`: `[1 0 0 −cx0; 0 1 0 −cy; 0 0 0 f; 0 0 −1/Tx (cx0 − cx1)/Tx]`.
fn from_q(q: &Matrix) -> Result<Calib> {
    if (q.rows, q.cols) != (4, 4) {
        bail!("Q must be 4x4");
    }
    let tx = -1.0 / q.at(3, 2);
    let (cx0, f) = (-q.at(0, 3), q.at(2, 3));
    Ok(Calib {
        fx: f,
        fy: f,
        cx0,
        cx1: cx0 - q.at(3, 3) * tx,
        cy: -q.at(1, 3),
        baseline: tx.abs(),
    })
}

/// A matrix read from a FileStorage file.
#[derive(Debug)]
struct Matrix {
    rows: usize,
    cols: usize,
    data: Vec<f64>,
}

impl Matrix {
    fn at(&self, r: usize, c: usize) -> f64 {
        self.data[r * self.cols + c]
    }
}

/// The `!!opencv-matrix` (YAML) or `type_id="opencv-matrix"` (XML) node `name`: its `rows`,
/// `cols` and `data`. FileStorage YAML is not standard YAML (`%YAML:1.0`, the tag), so this
/// reads just the fields it needs.
fn opencv_matrix(text: &str, name: &str) -> Result<Matrix> {
    let body = if text.trim_start().starts_with('<') {
        let open = format!("<{name}");
        let start = text.find(&open).ok_or_else(|| anyhow!("no {name}"))?;
        let end = text[start..]
            .find(&format!("</{name}>"))
            .ok_or_else(|| anyhow!("{name} is not closed"))?;
        &text[start..start + end]
    } else {
        let key = format!("\n{name}:");
        let start = text.find(&key).ok_or_else(|| anyhow!("no {name}"))?;
        let rest = &text[start + key.len()..];
        // The node ends at the next top-level key (a line starting with a letter).
        let end = rest
            .match_indices('\n')
            .map(|(i, _)| i)
            .find(|&i| rest[i + 1..].starts_with(|ch: char| ch.is_ascii_alphabetic()) && rest[..i].contains(']'))
            .unwrap_or(rest.len());
        &rest[..end]
    };
    let field = |k: &str| -> Result<&str> {
        let yaml = format!("{k}:");
        let xml = format!("<{k}>");
        if let Some(i) = body.find(&xml) {
            let s = &body[i + xml.len()..];
            let e = s
                .find(&format!("</{k}>"))
                .ok_or_else(|| anyhow!("{name}.{k} is not closed"))?;
            Ok(&s[..e])
        } else if let Some(i) = body.find(&yaml) {
            let s = &body[i + yaml.len()..];
            if k == "data" {
                let a = s.find('[').ok_or_else(|| anyhow!("{name}.data has no ["))? + 1;
                let b = s[a..].find(']').ok_or_else(|| anyhow!("{name}.data has no ]"))?;
                Ok(&s[a..a + b])
            } else {
                Ok(s.split(['\n', ',', '}']).next().unwrap_or(""))
            }
        } else {
            bail!("{name} has no {k}")
        }
    };
    let int = |k: &str| -> Result<usize> {
        field(k)?
            .trim()
            .parse()
            .map_err(|_| anyhow!("{name}.{k} is not a whole number"))
    };
    let (rows, cols) = (int("rows")?, int("cols")?);
    let data: Vec<f64> = field("data")?
        .split(|ch: char| ch == ',' || ch.is_whitespace())
        .filter(|s| !s.is_empty())
        .map(|s| {
            s.parse::<f64>()
                .map_err(|_| anyhow!("{name}.data: `{s}` is not a number"))
        })
        .collect::<Result<_>>()?;
    if rows == 0 || cols == 0 || data.len() != rows * cols {
        bail!("{name}: {} values for {rows}x{cols}", data.len());
    }
    Ok(Matrix { rows, cols, data })
}

/// Depth in metres per pixel, 0 where unknown: no disparity, at or behind infinity, or (with
/// `max_u`) too uncertain.
pub fn depth(c: &Calib, disparity: &[f32], uncertainty: &[f32], max_u: Option<f32>) -> Vec<f32> {
    let offset = c.cx1 - c.cx0;
    disparity
        .iter()
        .zip(uncertainty)
        .map(|(&d, &u)| {
            let d = d as f64 + offset;
            let sure = max_u.is_none_or(|m| u <= m);
            if d.is_finite() && d > 0.0 && sure {
                (c.fx * c.baseline / d) as f32
            } else {
                0.0
            }
        })
        .collect()
}

/// 16-bit millimetres of a depth map (0 = unknown, and past 65.535 m).
pub fn millimetres(depth: &[f32]) -> Vec<u16> {
    depth
        .iter()
        .map(|&z| {
            let mm = (z as f64 * 1000.0).round();
            if z > 0.0 && mm <= 65535.0 {
                mm.max(1.0) as u16
            } else {
                0
            }
        })
        .collect()
}

/// A binary little-endian PLY of every pixel with a known depth, coloured from `rgb`.
pub fn ply(c: &Calib, depth: &[f32], rgb: &[u8], width: usize) -> Vec<u8> {
    let n = depth.iter().filter(|&&z| z > 0.0).count();
    let mut out = format!(
        "ply\nformat binary_little_endian 1.0\ncomment dv: metres, left camera frame (x right, y down, z forward)\n\
         element vertex {n}\nproperty float x\nproperty float y\nproperty float z\n\
         property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
    )
    .into_bytes();
    out.reserve(n * 15);
    for (i, &z) in depth.iter().enumerate().filter(|(_, &z)| z > 0.0) {
        let (u, v) = ((i % width) as f64, (i / width) as f64);
        let zf = z as f64;
        let x = (u - c.cx0) * zf / c.fx;
        let y = (v - c.cy) * zf / c.fy;
        for f in [x as f32, y as f32, z] {
            out.extend_from_slice(&f.to_le_bytes());
        }
        out.extend_from_slice(&rgb[3 * i..3 * i + 3]);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    const P: &str = "%YAML:1.0\n---\nP1: !!opencv-matrix\n   rows: 3\n   cols: 4\n   dt: d\n   data: [ 450., 0., 300., 0., 0., 451., 250., 0.,\n       0., 0., 1., 0. ]\nP2: !!opencv-matrix\n   rows: 3\n   cols: 4\n   dt: d\n   data: [ 450., 0., 310., -33.75, 0., 451., 250., 0., 0., 0., 1., 0. ]\n";

    #[test]
    fn opencv_yaml_projections() {
        let (p1, p2) = (opencv_matrix(P, "P1").unwrap(), opencv_matrix(P, "P2").unwrap());
        let c = from_projections(&p1, &p2).unwrap();
        assert_eq!((c.fx, c.fy, c.cx0, c.cx1, c.cy), (450.0, 451.0, 300.0, 310.0, 250.0));
        assert!((c.baseline - 0.075).abs() < 1e-12);
    }

    #[test]
    fn malformed_matrices_are_errors_not_panics() {
        for text in [
            "%YAML:1.0\nP1: !!opencv-matrix\n   rows: 1\n   cols: 1\n   data: ] [ 1.\n",
            "%YAML:1.0\nP1: !!opencv-matrix\n   rows: 1\n   cols: 1\n   data: [ 1.\n",
            "%YAML:1.0\nP1: !!opencv-matrix\n   rows: 2\n   cols: 1\n   data: [ 1. ]\n",
            "<?xml version=\"1.0\"?><opencv_storage><P1><rows>1</rows><cols>1</cols><data>x</data></P1>",
        ] {
            assert!(opencv_matrix(text, "P1").is_err(), "{text}");
        }
    }

    #[test]
    fn q_gives_the_same_rig_as_the_projections() {
        // OpenCV's Q for the rig above: Tx = −0.075, cx0 − cx1 = −10.
        let tx = -0.075;
        let q = format!(
            "<?xml version=\"1.0\"?>\n<opencv_storage>\n<Q type_id=\"opencv-matrix\">\n  <rows>4</rows>\n  <cols>4</cols>\n  <dt>d</dt>\n  <data>\n    1. 0. 0. -300. 0. 1. 0. -250. 0. 0. 0. 450. 0. 0. {} {}</data></Q>\n</opencv_storage>\n",
            -1.0 / tx,
            -10.0 / tx
        );
        let c = from_q(&opencv_matrix(&q, "Q").unwrap()).unwrap();
        assert_eq!((c.fx, c.cx0, c.cy), (450.0, 300.0, 250.0));
        assert!(
            (c.cx1 - 310.0).abs() < 1e-9 && (c.baseline - 0.075).abs() < 1e-12,
            "{c:?}"
        );
    }

    #[test]
    fn depth_uses_the_principal_point_offset_and_drops_the_unsure() {
        let c = Calib {
            fx: 450.0,
            fy: 450.0,
            cx0: 300.0,
            cx1: 310.0,
            cy: 250.0,
            baseline: 0.1,
        };
        let z = depth(&c, &[35.0, 0.0, -20.0, 35.0], &[0.5, 0.5, 0.5, 4.0], Some(2.0));
        assert_eq!(z[0], 1.0); // 450 · 0.1 / (35 + 10)
        assert_eq!(&z[1..], &[45.0 / 10.0, 0.0, 0.0]); // 0 px + offset 10; behind; unsure
        assert_eq!(millimetres(&[1.0, 0.0, 70.0, 0.0004]), vec![1000, 0, 0, 1]);
    }

    #[test]
    fn ply_holds_the_known_pixels_with_their_colours() {
        let c = Calib {
            fx: 100.0,
            fy: 100.0,
            cx0: 1.0,
            cx1: 1.0,
            cy: 0.0,
            baseline: 0.1,
        };
        let bytes = ply(&c, &[2.0, 0.0, 4.0], &[1, 2, 3, 4, 5, 6, 7, 8, 9], 3);
        let text = String::from_utf8_lossy(&bytes);
        let head = text.find("end_header\n").unwrap() + "end_header\n".len();
        assert!(text.contains("element vertex 2\n"));
        let body = &bytes[head..];
        assert_eq!(body.len(), 2 * 15);
        let f = |o: usize| f32::from_le_bytes(body[o..o + 4].try_into().unwrap());
        assert_eq!((f(0), f(4), f(8)), (-0.02, 0.0, 2.0)); // pixel (0, 0): x = (0 − 1)·2/100
        assert_eq!(&body[12..15], &[1, 2, 3]);
        assert_eq!((f(15), f(23)), (0.04, 4.0)); // pixel (2, 0)
        assert_eq!(&body[27..30], &[7, 8, 9]);
    }
}
