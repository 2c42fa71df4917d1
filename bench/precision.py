"""Accuracy cost of f16 and int8 graphs against f32, on a few small synthetic pairs.

    python bench/precision.py --dv target/release/dv --size 64x48 --count 3

Crops the top-left WxH of the first COUNT pairs of a synthetic folder (default
`tests/data/synthetic`), runs `dv infer` with each precision (same seed and preset), and
prints per precision the mean |d - d_f32| and the EPE against the ground truth. The pairs are
small because f16 has no kernels on x86: tract emulates it there, 300-1000x slower (its speed
means something only on ARM cores with FP16 arithmetic).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile

import numpy as np
from PIL import Image

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "targets"))
from pfm_diff import read  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dv", default="target/release/dv")
    p.add_argument("--data", default="tests/data/synthetic")
    p.add_argument("--size", default="64x48")
    p.add_argument("--count", type=int, default=3)
    p.add_argument("--precisions", default="f32,f16,int8")
    p.add_argument("--preset", default="acvnet-sceneflow",
                   help="a dv preset, or `default` for the bundle's default (what dv runs without one)")
    p.add_argument("--model", help="a bundle folder (default: the one built into dv)")
    a = p.parse_args()
    w, h = (int(v) for v in a.size.split("x"))
    precs = a.precisions.split(",")
    diffs = {q: [] for q in precs}
    epes = {q: [] for q in precs}
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(a.count):
            src = os.path.join(a.data, f"{i:04d}")
            pair = []
            for n in ("left", "right"):
                out = os.path.join(tmp, f"{i}_{n}.png")
                Image.open(os.path.join(src, f"{n}.png")).convert("RGB").crop((0, 0, w, h)).save(out)
                pair.append(out)
            (gw, gh), gt = read(os.path.join(src, "disp.pfm"))
            gt = np.array(gt, dtype=np.float32).reshape(gh, gw)[:h, :w]
            res = {}
            for q in precs:
                out = os.path.join(tmp, f"{i}_{q}.pfm")
                model = ["--model", a.model] if a.model else []
                method = [] if a.preset == "default" else ["--preset", a.preset]
                cmd = [a.dv, "infer", *pair, "-o", out, "--precision", q, *method, *model]
                r = subprocess.run(cmd, capture_output=True, text=True)
                if r.returncode != 0:
                    sys.exit(f"dv infer --precision {q}: {r.stderr.strip()}")
                res[q] = np.array(read(out)[1], dtype=np.float32).reshape(h, w)
            for q in precs:
                diffs[q].append(float(np.abs(res[q] - res[precs[0]]).mean()))
                m = (gt > 0) & (gt < 192) & np.isfinite(gt)
                epes[q].append(float(np.abs(res[q] - gt)[m].mean()))
    print(f"{a.count} synthetic pairs cropped to {w}x{h}, preset {a.preset}")
    print(f"{'precision':<10} {'mean |d - d_' + precs[0] + '| px':>22} {'EPE px':>8}")
    for q in precs:
        print(f"{q:<10} {np.mean(diffs[q]):>22.4f} {np.mean(epes[q]):>8.3f}")


if __name__ == "__main__":
    main()
