"""Real rectified pairs without ground truth: the OAK-D pairs that stereodemo ships.

``tests/data/oakd/`` holds the 12 pairs (640×480, grey, MIT licence in that folder) and their
calibration. Four are **held back for validation only** and never trained on
(``VALIDATION``); the others may be used for self-supervised training and pictures.

Without ground truth, two proxies measure a disparity map ``d`` of the left view:
- **photometric error**: the mean absolute grey-level difference (0–255) between the left
  image and the right image sampled at ``x − d(x)``, over the pixels that are in frame and not
  occluded (a left pixel is occluded when a nearer pixel of the same row lands within half a
  pixel of where it lands in the right view);
- **left-right inconsistency**: the share of in-frame pixels whose disparity differs by more
  than 1 px from the right view's disparity at ``x − d(x)`` (the right view's map is the
  method run on the mirrored, swapped pair).

    python -m models.oakd --ckpt models/checkpoints/ref-dv.pt --methods base,bundle-default
    python -m models.oakd --ckpt ... --picture models/oakd_sheet.png
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os

import numpy as np

DIR = os.path.join(os.path.dirname(__file__), "..", "tests", "data", "oakd")
VALIDATION = ("bedroom_chair", "desk", "stairs", "toy")
TRAINING = ("corridor", "cycles", "donkey_toy", "kid_bedroom", "living_room", "pov_controllers", "pov_hands", "selfie")


def load(name: str, folder: str = DIR) -> tuple[np.ndarray, np.ndarray]:
    """The pair ``name`` as RGB uint8 (grey replicated over the three channels)."""
    from PIL import Image

    views = [np.asarray(Image.open(os.path.join(folder, f"{name}_{s}.png")).convert("RGB")) for s in ("left", "right")]
    return views[0], views[1]


def _sample_row(img: np.ndarray, x: np.ndarray) -> np.ndarray:
    """``img[y, x]`` with linear interpolation along rows; ``img`` H×W, ``x`` H×W float in frame."""
    x0 = np.clip(np.floor(x).astype(np.int64), 0, img.shape[1] - 1)
    x1 = np.clip(x0 + 1, 0, img.shape[1] - 1)
    f = x - np.floor(x)
    return np.take_along_axis(img, x0, 1) * (1 - f) + np.take_along_axis(img, x1, 1) * f


def occluded(d: np.ndarray) -> np.ndarray:
    """Left pixels hidden in the right view by a nearer pixel of the same row (forward z-test)."""
    h, w = d.shape
    xr = np.arange(w)[None, :] - d
    occ = np.zeros((h, w), bool)
    # Scanning right to left, a pixel is occluded when some pixel to its right lands at or left
    # of its own landing position (minus half a pixel): that pixel is nearer and covers it.
    best = np.full(h, np.inf)
    for x in range(w - 1, -1, -1):
        occ[:, x] = xr[:, x] > best - 0.5
        best = np.minimum(best, xr[:, x])
    return occ


def proxies(left: np.ndarray, right: np.ndarray, d_left: np.ndarray, d_right: np.ndarray) -> dict:
    """Photometric error (grey levels) and left-right inconsistency (share) of ``d_left``."""
    gl = left.astype(np.float64).mean(2)
    gr = right.astype(np.float64).mean(2)
    h, w = d_left.shape
    xr = np.arange(w)[None, :] - d_left.astype(np.float64)
    inside = (xr >= 0) & (xr <= w - 1)
    ok = inside & ~occluded(d_left)
    photo = np.abs(gl - _sample_row(gr, np.clip(xr, 0, w - 1)))
    dr = _sample_row(d_right.astype(np.float64), np.clip(xr, 0, w - 1))
    lr = np.abs(d_left - dr) > 1.0
    return {"photometric": float(photo[ok].mean()), "lr_inconsistent": float(lr[inside].mean()), "coverage": float(ok.mean())}


def both_views(run, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``run(left, right)`` and the right view's map from the mirrored, swapped pair."""
    d_left = run(left, right)
    d_right = run(right[:, ::-1].copy(), left[:, ::-1].copy())[:, ::-1]
    return d_left, d_right


def methods(ckpt: str | None, names: list[str]) -> dict:
    """``{name: run(left, right) -> (disparity, uncertainty or None)}`` for SGBM, PSMNet and ours."""
    out = {}
    for n in names:
        if n == "sgbm":
            from . import sgbm

            with open(sgbm.PARAMS_FILE) as f:
                params = json.load(f)
            out[n] = lambda l, r, p=params: (sgbm.run_sgbm(l, r, **p), None)
        elif n == "psmnet":
            from . import teacher

            net = teacher.PSMNet()
            out[n] = lambda l, r, t=net: (t.run(l, r), None)
        else:
            from .pipeline import Model

            model = Model(ckpt)
            out[n] = lambda l, r, m=model, k=n: m.run_with_uncertainty(l, r, k)
    return out


def evaluate(runs: dict, pairs: tuple[str, ...], cache: str | None = None, tag: str = "") -> dict:
    """``{method: {pair: proxies} | {"mean": ...}}``; maps are cached as ``.npz`` under ``cache``,
    our methods' under their checkpoint's ``tag`` too (another checkpoint never reads them)."""
    res: dict = {}
    for name, run in runs.items():
        rows = {}
        for p in pairs:
            left, right = load(p)
            key = name if name in ("sgbm", "psmnet") or not tag else f"{name}@{tag}"
            path = cache and os.path.join(cache, f"{key}-{p}.npz")
            if path and os.path.exists(path):
                z = np.load(path)
                dl, dr = z["left"], z["right"]
            else:
                dl, dr = both_views(lambda a, b: run(a, b)[0], left, right)
                if path:
                    os.makedirs(cache, exist_ok=True)
                    np.savez_compressed(path, left=dl, right=dr)
            rows[p] = proxies(left, right, dl, dr)
        rows["mean"] = {k: float(np.mean([rows[p][k] for p in pairs])) for k in rows[pairs[0]]}
        res[name] = rows
    return res


def picture(path: str, runs: dict, ours: str, pairs: tuple[str, ...], max_disp: float = 96.0) -> None:
    """Rows of left | SGBM | ours | ours' uncertainty, one per pair (colour-mapped, turbo)."""
    import cv2
    from PIL import Image

    from .synth import colorize

    rows = []
    for p in pairs:
        left, right = load(p)
        s, _ = runs["sgbm"](left, right)
        d, u = runs[ours](left, right)
        uu = cv2.applyColorMap(np.clip(u / 8.0 * 255, 0, 255).astype(np.uint8), cv2.COLORMAP_INFERNO)[..., ::-1]
        rows.append(np.concatenate([left, colorize(s, max_disp), colorize(d, max_disp), uu], 1))
    img = np.concatenate(rows, 0)
    Image.fromarray(img).resize((img.shape[1] // 2, img.shape[0] // 2), Image.LANCZOS).save(path)


def table(res: dict) -> str:
    """Markdown: mean photometric error and left-right inconsistency per method."""
    lines = ["| method | photometric error (grey levels) | left-right inconsistent % | pixels scored % |", "|---|---|---|---|"]
    for m, rows in res.items():
        r = rows["mean"]
        lines.append(f"| {m} | {r['photometric']:.2f} | {100 * r['lr_inconsistent']:.2f} | {100 * r['coverage']:.1f} |")
    return "\n".join(lines)


def main() -> None:
    """Command line (see module docs)."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--ckpt", default="models/checkpoints/ref-dv.pt")
    p.add_argument("--methods", default="sgbm,base,bundle-default")
    p.add_argument("--pairs", default=",".join(VALIDATION), help="comma-separated pair names (default: the validation four)")
    p.add_argument("--cache", help="folder for the maps (reused when present)")
    p.add_argument("--picture", help="write left | SGBM | ours | uncertainty rows for --picture-pairs")
    p.add_argument("--picture-pairs", default=",".join(VALIDATION + TRAINING[:4]))
    p.add_argument("--ours", default="bundle-default", help="the method shown in the picture")
    p.add_argument("--json")
    p.add_argument("--threads", type=int, default=2)
    a = p.parse_args()
    import torch

    torch.set_num_threads(a.threads)
    names = a.methods.split(",")
    runs = methods(a.ckpt, sorted(set(names + (["sgbm", a.ours] if a.picture else []))))
    if a.picture:
        picture(a.picture, runs, a.ours, tuple(a.picture_pairs.split(",")))
    with open(a.ckpt, "rb") as f:
        tag = hashlib.sha256(f.read()).hexdigest()[:12]
    res = evaluate({n: runs[n] for n in names}, tuple(a.pairs.split(",")), a.cache, tag)
    print(table(res))
    if a.json:
        with open(a.json, "w") as f:
            json.dump(res, f, indent=1)


if __name__ == "__main__":
    main()
