"""Parity fixtures for the Rust side (``tests/fixtures/``): a small pair, every graph's output,
and a full DiffuVolume chain with its noise draws recorded (DESIGN §1.4 order).

    python -m models.fixtures --ckpt models/runs/ref/dv.pt --out tests/fixtures

Files (little-endian f32 ``.npy`` unless noted):
``left.png``, ``right.png`` (uint8 RGB, already a multiple of the pad size),
``left_normalised``, ``right_normalised`` ``[1,3,H,W]``, ``gwc_left`` …
``cat_right`` (encoder outputs ``[1,F,h,w]``), ``volume`` ``[1,C,L,h,w]``, ``base_cost``
``[1,1,L,h,w]``, ``filter_probe`` and ``aggregator_cost`` (the aggregator on a fixed filter),
``base_disparity`` ``[H,W]``, ``noise_NN`` (the recorded draws, ``[L,h,w]`` each, in order),
``step_NN_disparity`` and ``dv_disparity`` ``[H,W]`` for preset ``acvnet-sceneflow``. The
graph outputs take the f32 ``volume``; the chain (``base_disparity`` on) takes it rounded to
f16, as the runtime stores it, and ``base_disparity_f32_volume`` is the base from the f32
volume (what that rounding costs).
"""

from __future__ import annotations

import argparse
import json
import os

import numpy as np
import torch
from PIL import Image

from . import net, sampler, synth
from .pipeline import Model


def main() -> None:
    """Command line (see module docs)."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--ckpt", default="models/runs/ref/dv.pt")
    p.add_argument("--out", default="tests/fixtures")
    p.add_argument("--height", type=int, default=32)
    p.add_argument("--width", type=int, default=64)
    p.add_argument("--preset", default="acvnet-sceneflow")
    a = p.parse_args()
    os.makedirs(a.out, exist_ok=True)
    m = Model(a.ckpt)
    # A test-split scene (never seen in training), rendered small; disparities scaled to fit.
    s = synth.render(synth.SPLITS["test"][0] + 999, a.height, a.width, max_disp=min(180.0, a.width * 0.5))
    Image.fromarray(s.left).save(f"{a.out}/left.png")
    Image.fromarray(s.right).save(f"{a.out}/right.png")
    save = lambda name, t: np.save(f"{a.out}/{name}.npy", np.ascontiguousarray(np.asarray(t, dtype="<f4")))  # noqa: E731
    with torch.no_grad():
        lt = net.normalise(torch.from_numpy(s.left)[None])
        rt = net.normalise(torch.from_numpy(s.right)[None])
        save("left_normalised", lt)
        save("right_normalised", rt)
        feats = m.encoder(lt, rt)
        for name, t in zip(["gwc_left", "gwc_right", "cat_left", "cat_right"], feats):
            save(name, t)
        vol = net.build_volume(*feats)
        save("volume", vol)
        base_cost = m.base.cost5d(vol)
        save("base_cost", base_cost)
        probe = torch.rand(1, 1, net.LEVELS, vol.shape[3], vol.shape[4], generator=torch.Generator().manual_seed(5))
        save("filter_probe", probe)
        save("aggregator_cost", m.dv.cost5d(vol, probe))
        # The chain reads the volume as the runtime stores it between steps, in f16 (DESIGN §2,
        # issue 4): that rounding is a runtime choice measured on its own (the f32-volume base
        # below), not a difference in the math the parity test checks.
        vol16 = vol.half().float()
        save("base_disparity_f32_volume", net.regress(base_cost[:, 0])[0][0])
        d_base, u_base = net.regress(m.base.cost5d(vol16)[:, 0])
        save("base_disparity", d_base[0])
        save("base_uncertainty", u_base[0])
        noise = sampler.Noise(seed=123, record=True)
        d, u, steps = sampler.sample(vol16, m.base, m.dv, m.bias, sampler.PRESETS[a.preset], noise)
    for i, n in enumerate(noise.drawn):
        save(f"noise_{i:02d}", n)
    for i, st in enumerate(steps):
        save(f"step_{i:02d}_disparity", st)
    save("dv_disparity", d)
    save("dv_uncertainty", u)
    with open(f"{a.out}/fixtures.json", "w") as f:
        json.dump({"preset": a.preset, "noise_draws": len(noise.drawn), "height": a.height, "width": a.width,
                   "checkpoint_iterations": m.iters}, f, indent=1)
    print(f"wrote {a.out}: {len(noise.drawn)} noise draws, {len(steps)} steps")


if __name__ == "__main__":
    main()
