"""OpenCV StereoSGBM baseline (3-way mode, holes filled to full density) on our synthetic data.

    python -m models.sgbm --tune                     # pick parameters on the validation split
    python -m models.sgbm --split test --count 50    # evaluate with the tuned parameters

Tuning uses only the validation split (seeds disjoint from train and test).
"""

from __future__ import annotations

import argparse
import itertools
import json
import os

import numpy as np

from . import metrics, synth

PARAMS_FILE = os.path.join(os.path.dirname(__file__), "sgbm_params.json")


def fill_holes(disp: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Full density: each invalid pixel takes the smaller of its nearest valid neighbours on
    the same row (the background side, as occlusions are), or the row's only valid side."""
    h, w = disp.shape
    out = disp.copy()
    idx = np.arange(w)
    for y in range(h):
        v = valid[y]
        if not v.any():
            out[y] = np.median(disp[valid]) if valid.any() else 0.0
            continue
        left = np.where(v, idx, -1)
        left = np.maximum.accumulate(left)
        right = np.where(v, idx, w)
        right = np.minimum.accumulate(right[::-1])[::-1]
        lv = np.where(left >= 0, disp[y, np.clip(left, 0, w - 1)], np.inf)
        rv = np.where(right < w, disp[y, np.clip(right, 0, w - 1)], np.inf)
        out[y] = np.where(v, disp[y], np.minimum(lv, rv))
    return out


def run_sgbm(left: np.ndarray, right: np.ndarray, block: int, p1: int, p2: int, uniq: int, maxdisp: int = 192, fill: bool = True) -> np.ndarray:
    """Filled SGBM disparity (pixels) of an RGB uint8 pair (``fill=False``: raw, −1 = no match)."""
    import cv2

    sgbm = cv2.StereoSGBM_create(
        minDisparity=0,
        numDisparities=maxdisp,
        blockSize=block,
        P1=p1 * 3 * block * block,
        P2=p2 * 3 * block * block,
        disp12MaxDiff=1,
        uniquenessRatio=uniq,
        speckleWindowSize=100,
        speckleRange=2,
        mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY,
    )
    # OpenCV leaves the leftmost `numDisparities` columns unmatched; pad both views on the
    # left by that much (edge replication) so every real column gets a full search range.
    pad = ((0, 0), (maxdisp, 0), (0, 0))
    lp, rp = np.pad(left, pad, mode="edge"), np.pad(right, pad, mode="edge")
    raw = sgbm.compute(lp[..., ::-1].copy(), rp[..., ::-1].copy()).astype(np.float32)[:, maxdisp:] / 16.0
    valid = raw >= 0
    return fill_holes(raw, valid) if fill else np.where(valid, raw, -1.0).astype(np.float32)


def evaluate_split(split: str, count: int, params: dict, height: int, width: int) -> dict:
    """Mean metrics of SGBM with ``params`` over ``count`` scenes of ``split``."""
    acc = metrics.Mean()
    for s in synth.scenes(split, count, height, width):
        acc.add(metrics.evaluate(run_sgbm(s.left, s.right, **params), s.disparity))
    return acc.mean()


def main() -> None:
    """Command line (see module docs)."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tune", action="store_true")
    synth.add_split_args(p, 50)
    a = p.parse_args()
    if a.tune:
        best = None
        for block, p1, p2, uniq in itertools.product([3, 5, 7, 9], [4, 8], [32, 64], [5, 10]):
            params = dict(block=block, p1=p1, p2=p2, uniq=uniq)
            m = evaluate_split("val", a.count, params, a.height, a.width)
            print(params, f"EPE {m['epe']:.3f}", flush=True)
            if best is None or m["epe"] < best[0]:
                best = (m["epe"], params)
        with open(PARAMS_FILE, "w") as f:
            json.dump(best[1], f, indent=1)
        print("best", best)
    else:
        with open(PARAMS_FILE) as f:
            params = json.load(f)
        m = evaluate_split(a.split, a.count, params, a.height, a.width)
        print(json.dumps({"method": "sgbm", "params": params, "split": a.split, **m}))


if __name__ == "__main__":
    main()
