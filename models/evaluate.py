"""Evaluate a checkpoint on the synthetic split, side by side with OpenCV StereoSGBM.

    python -m models.evaluate --ckpt models/runs/ref/dv.pt --split test --count 50
    python -m models.evaluate --ckpt models/runs/ref/dv.pt --split val --choose-preset

Methods: the base network, DiffuVolume with each preset (DESIGN §1.5) and "no iteration",
and SGBM (parameters tuned on the validation split by ``python -m models.sgbm --tune``).
Prints a markdown table (EPE, bad-1/2/3, D1 in %) and writes JSON with ``--json``.
"""

from __future__ import annotations

import argparse
import json
import time

import torch

from . import metrics, sampler, sgbm, synth
from .pipeline import Model


def evaluate(model: Model, methods: list[str], split: str, count: int, height: int, width: int, with_sgbm: bool, seed: int = 0) -> dict:
    """{method: mean metrics (+ seconds per frame)} over ``count`` scenes of ``split``."""
    acc = {m: metrics.Mean() for m in methods + (["sgbm"] if with_sgbm else [])}
    secs = {m: 0.0 for m in acc}
    params = None
    if with_sgbm:
        with open(sgbm.PARAMS_FILE) as f:
            params = json.load(f)
    for i, s in enumerate(synth.scenes(split, count, height, width)):
        for m in methods:
            t0 = time.perf_counter()
            d = model.run(s.left, s.right, m, seed=seed + i)
            secs[m] += time.perf_counter() - t0
            acc[m].add(metrics.evaluate(d, s.disparity))
        if with_sgbm:
            t0 = time.perf_counter()
            d = sgbm.run_sgbm(s.left, s.right, **params)
            secs["sgbm"] += time.perf_counter() - t0
            acc["sgbm"].add(metrics.evaluate(d, s.disparity))
    return {m: acc[m].mean() | {"seconds": secs[m] / count} for m in acc}


def renewal_stats(model: Model, presets: list[str], split: str, count: int, height: int, width: int) -> dict:
    """{preset: mean share of cells reset by each renewal, per step} over ``count`` scenes: why
    a preset's renewal helps or hurts (a share near 1 re-noises almost the whole state)."""
    shares: dict = {p: [] for p in presets}
    for i, s in enumerate(synth.scenes(split, count, height, width)):
        vol = model.volume(model.pad(s.left), model.pad(s.right))
        for p in presets:
            renewed: list = []
            sampler.sample(vol, model.base, model.dv, model.bias, sampler.config(p), sampler.Noise(i), renewed)
            shares[p].append(renewed)
    return {p: [float(sum(r[k] for r in rows) / len(rows)) for k in range(len(rows[0]))] for p, rows in shares.items() if rows and rows[0]}


def table(res: dict) -> str:
    """Markdown table of :func:`evaluate`'s result."""
    rows = ["| method | EPE | bad-1 % | bad-2 % | bad-3 % | D1 % | s/frame |", "|---|---|---|---|---|---|---|"]
    for m, r in res.items():
        rows.append(
            f"| {m} | {r['epe']:.3f} | {100 * r['bad1']:.2f} | {100 * r['bad2']:.2f} | {100 * r['bad3']:.2f} | {100 * r['d1']:.2f} | {r['seconds']:.3f} |"
        )
    return "\n".join(rows)


def main() -> None:
    """Command line (see module docs)."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--ckpt", default="models/runs/ref/dv.pt")
    synth.add_split_args(p, 50)
    p.add_argument("--methods", default="base,acvnet-sceneflow,no-iteration")
    p.add_argument("--no-sgbm", action="store_true")
    p.add_argument("--choose-preset", action="store_true", help="evaluate every preset; print the best by EPE")
    p.add_argument("--json")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--renewal-stats", action="store_true", help="print the share of cells each renewal resets, per preset and step")
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    model = Model(a.ckpt)
    if a.renewal_stats:
        presets = [m for m in a.methods.split(",") if m in sampler.PRESETS and sampler.PRESETS[m].renewal]
        for preset, per_step in renewal_stats(model, presets, a.split, a.count, a.height, a.width).items():
            print(f"{preset}: cells renewed per step " + ", ".join(f"{100 * v:.1f} %" for v in per_step))
        return
    methods = list(sampler.PRESETS) if a.choose_preset else a.methods.split(",")
    res = evaluate(model, methods, a.split, a.count, a.height, a.width, not a.no_sgbm)
    print(f"checkpoint {a.ckpt} ({model.iters} iterations), {a.split} split, {a.count} scenes {a.width}x{a.height}")
    print(table(res))
    if a.choose_preset:
        best = min((m for m in methods if m != "no-iteration"), key=lambda m: res[m]["epe"])
        print(f"best preset on {a.split}: {best}")
    if a.json:
        with open(a.json, "w") as f:
            json.dump(res, f, indent=1)


if __name__ == "__main__":
    main()
