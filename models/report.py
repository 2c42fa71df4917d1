"""Size report of the reference networks at a given image size: FLOPs (2 × multiply-adds of
every convolution / linear layer), parameters, the largest activations, and the time MLP's
share of the parameters.

    python -m models.report --width 640 --height 480
"""

from __future__ import annotations

import argparse

import torch
import torch.nn as nn

from . import net


def _macs(module: nn.Module, out: torch.Tensor) -> int:
    if isinstance(module, (nn.Conv2d, nn.Conv3d)):
        k = int(torch.tensor(module.kernel_size).prod())
        return out.numel() * k * module.in_channels // module.groups
    if isinstance(module, nn.ConvTranspose3d):
        # Each input voxel scatters Cin × Cout × k³ products.
        k = int(torch.tensor(module.kernel_size).prod())
        return (out.numel() // module.out_channels) // 8 * k * module.in_channels * module.out_channels
    if isinstance(module, nn.Linear):
        return out.numel() * module.in_features
    return 0


def measure(model: nn.Module, *args) -> tuple[int, int]:
    """(multiply-adds, largest single activation in bytes) of one forward pass."""
    total, largest = [0], [0]

    def hook(m, _inp, out):
        total[0] += _macs(m, out)
        largest[0] = max(largest[0], out.numel() * 4)

    hs = [m.register_forward_hook(hook) for m in model.modules() if not list(m.children())]
    with torch.no_grad():
        model(*args)
    for h in hs:
        h.remove()
    return total[0], largest[0]


def params(m: nn.Module) -> int:
    """Parameter count."""
    return sum(p.numel() for p in m.parameters())


def main() -> None:
    """Command line (see module docs)."""
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--height", type=int, default=480)
    a = p.parse_args()
    H, W = a.height, a.width
    enc, agg, tm = net.Encoder().eval(), net.Aggregator().eval(), net.TimeMLP()
    x = torch.zeros(1, 3, H, W)
    e_macs, e_act = measure(enc, x, x)
    vol = torch.zeros(1, net.VOLUME_CHANNELS, net.LEVELS, H // 4, W // 4)
    a_macs, a_act = measure(agg, vol, torch.zeros(1, 1, net.LEVELS, H // 4, W // 4))
    vol_mb = vol.numel() * 2 / 2**20
    print(f"size {W}x{H}")
    print(f"encoder: {2 * e_macs / 1e9:.2f} GFLOP, {params(enc)} parameters, largest activation {e_act / 2**20:.1f} MB")
    print(f"aggregator (one pass): {2 * a_macs / 1e9:.2f} GFLOP, {params(agg)} parameters, largest activation {a_act / 2**20:.1f} MB")
    print(f"DiffuVolume frame (encoder + base + 5 passes): {2 * (e_macs + 6 * a_macs) / 1e9:.2f} GFLOP")
    print(f"cost volume C={net.VOLUME_CHANNELS} x L={net.LEVELS}: {vol_mb:.1f} MB in f16, {2 * vol_mb:.1f} MB in f32")
    dv_net = params(enc) + params(agg)
    print(f"time MLP: {params(tm)} parameters = {100 * params(tm) / dv_net:.1f} % of encoder + aggregator "
          f"({100 * params(tm) / (dv_net + params(agg)):.1f} % counting the frozen base aggregator too)")


if __name__ == "__main__":
    main()
