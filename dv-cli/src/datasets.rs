//! Dataset layouts `dv eval` reads (DESIGN §6): which files make a frame.

use anyhow::{bail, Context, Result};
use std::path::{Path, PathBuf};

/// A dataset layout.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Format {
    /// `SCENE/im0.png`, `SCENE/im1.png`, `SCENE/disp0GT.pfm` (MiddEval3 folders).
    Middlebury,
    /// `colored_0/*_10.png`, `colored_1/*_10.png`, `disp_occ/*_10.png`.
    Kitti2012,
    /// `image_2/*_10.png`, `image_3/*_10.png`, `disp_occ_0/*_10.png`.
    Kitti2015,
    /// FlyingThings3D: `frames_*pass/.../left/*.png`, `disparity/.../left/*.pfm`.
    Sceneflow,
    /// ETH3D two-view: `SCENE/im0.png`, `SCENE/im1.png`, `disp0GT.pfm` next to them or in
    /// `two_view_training_gt/SCENE/`.
    Eth3d,
    /// Our generator's layout: `NNNN/left.png`, `NNNN/right.png`, `NNNN/disp.pfm`.
    Synthetic,
}

/// One stereo frame with its ground truth.
#[derive(Debug, Clone)]
pub struct Frame {
    /// A name unique in the dataset (its relative folder or file stem).
    pub name: String,
    /// Left image.
    pub left: PathBuf,
    /// Right image.
    pub right: PathBuf,
    /// Ground-truth disparity.
    pub gt: PathBuf,
}

/// Folders under `root` (itself included), depth-first, sorted, at most `depth` levels down.
fn folders(root: &Path, depth: usize, out: &mut Vec<PathBuf>) -> Result<()> {
    out.push(root.to_path_buf());
    if depth == 0 {
        return Ok(());
    }
    let mut subs: Vec<PathBuf> = std::fs::read_dir(root)
        .with_context(|| format!("cannot list {}", root.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.is_dir())
        .collect();
    subs.sort();
    for s in subs {
        folders(&s, depth - 1, out)?;
    }
    Ok(())
}

fn rel(root: &Path, p: &Path) -> String {
    let r = p.strip_prefix(root).unwrap_or(p).to_string_lossy().into_owned();
    if r.is_empty() {
        root.file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_else(|| ".".into())
    } else {
        r
    }
}

/// Frames whose left and right images sit in one folder (`left`, `right`, `gt` file names).
fn per_folder(root: &Path, names: [&str; 3], gt_elsewhere: impl Fn(&Path) -> Option<PathBuf>) -> Result<Vec<Frame>> {
    let mut dirs = Vec::new();
    folders(root, 3, &mut dirs)?;
    Ok(dirs
        .into_iter()
        .filter(|d| d.join(names[0]).is_file() && d.join(names[1]).is_file())
        .map(|d| {
            let mut gt = d.join(names[2]);
            if !gt.exists() {
                gt = gt_elsewhere(&d).unwrap_or(gt);
            }
            Frame {
                name: rel(root, &d),
                left: d.join(names[0]),
                right: d.join(names[1]),
                gt,
            }
        })
        .collect())
}

/// KITTI: frame `NNNNNN_10.png` in `left`, `right` and `gt` folders (under `training/` too).
fn kitti(root: &Path, [l, r, g]: [&str; 3]) -> Result<Vec<Frame>> {
    let base = if root.join(l).is_dir() {
        root.to_path_buf()
    } else {
        root.join("training")
    };
    if !base.join(l).is_dir() {
        bail!(
            "{}: no `{l}` folder (a KITTI layout has {l}/, {r}/, {g}/)",
            root.display()
        );
    }
    let mut names: Vec<String> = std::fs::read_dir(base.join(l))
        .with_context(|| format!("cannot list {}", base.join(l).display()))?
        .filter_map(|e| e.ok())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.ends_with("_10.png"))
        .collect();
    names.sort();
    Ok(names
        .into_iter()
        .map(|n| Frame {
            name: n.trim_end_matches(".png").to_string(),
            left: base.join(l).join(&n),
            right: base.join(r).join(&n),
            gt: base.join(g).join(&n),
        })
        .collect())
}

/// FlyingThings3D: every `.../left/*.png` under a `frames_*` folder.
fn sceneflow(root: &Path) -> Result<Vec<Frame>> {
    let mut dirs = Vec::new();
    folders(root, 8, &mut dirs)?;
    let mut out = Vec::new();
    for d in dirs.into_iter().filter(|d| d.file_name().is_some_and(|n| n == "left")) {
        let s = d.to_string_lossy().into_owned();
        let Some(pass) = ["frames_cleanpass", "frames_finalpass"]
            .into_iter()
            .find(|p| s.contains(p))
        else {
            continue;
        };
        let mut files: Vec<PathBuf> = std::fs::read_dir(&d)?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|e| e == "png"))
            .collect();
        files.sort();
        for left in files {
            let l = left.to_string_lossy().into_owned();
            let right = PathBuf::from(l.replacen("/left/", "/right/", 1));
            let gt = PathBuf::from(l.replacen(pass, "disparity", 1).trim_end_matches(".png").to_string() + ".pfm");
            out.push(Frame {
                name: rel(root, &left),
                left,
                right,
                gt,
            });
        }
    }
    Ok(out)
}

/// The frames of `root` in layout `format`, sorted by name.
pub fn frames(format: Format, root: &Path) -> Result<Vec<Frame>> {
    if !root.is_dir() {
        bail!("{}: not a folder", root.display());
    }
    let frames = match format {
        Format::Synthetic => per_folder(root, ["left.png", "right.png", "disp.pfm"], |_| None)?,
        Format::Middlebury => per_folder(root, ["im0.png", "im1.png", "disp0GT.pfm"], |_| None)?,
        Format::Eth3d => per_folder(root, ["im0.png", "im1.png", "disp0GT.pfm"], |d| {
            let scene = d.file_name()?;
            let gt_root = d.parent()?.with_file_name("two_view_training_gt");
            Some(gt_root.join(scene).join("disp0GT.pfm"))
        })?,
        Format::Kitti2012 => kitti(root, ["colored_0", "colored_1", "disp_occ"])?,
        Format::Kitti2015 => kitti(root, ["image_2", "image_3", "disp_occ_0"])?,
        Format::Sceneflow => sceneflow(root)?,
    };
    if frames.is_empty() {
        bail!("{}: no frames in the {format:?} layout", root.display());
    }
    Ok(frames)
}
