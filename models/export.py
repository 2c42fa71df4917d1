"""Export a checkpoint as a model bundle (DESIGN §4) and check it with onnxruntime.

    python -m models.export --ckpt models/runs/ref/dv.pt --out models/bundle

Writes ``encoder.onnx`` (features form), ``base_aggregator.onnx``, ``aggregator.onnx``
(inputs ``volume`` and ``filter``), ``time_bias.bin`` (``b(t)`` for all T, f32 LE
``[T][L]``) and ``model.toml`` with SHA-256s; then runs every graph in onnxruntime on a
random input and prints the max abs difference against PyTorch.
"""

from __future__ import annotations

import argparse
import copy
import hashlib
import os

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from . import net
from .pipeline import Model

OPSET = 17


class EncoderGraph(nn.Module):
    """left, right -> gwc_left, gwc_right, cat_left, cat_right."""

    def __init__(self, enc: net.Encoder):
        super().__init__()
        self.enc = enc

    def forward(self, left, right):
        return self.enc(left, right)


class PhaseDeconv3d(nn.Module):
    """``ConvTranspose3d(k=3, s=2, p=1, output_padding=1)`` + eval BatchNorm, as one 2×2×2 conv.

    The same function, written so tract never builds the transposed conv's column buffer
    (27·C_out rows per input voxel) or its bias broadcast to the output shape — together
    ~190 MB at 640x480. Output voxel o = 2i + k − 1 on each axis, so even outputs take tap
    k=1 at i=o/2 and odd outputs taps k=2 at i and k=0 at i+1: each of the 8 parity phases is
    a conv with a 1- or 2-wide kernel over offsets {0, 1}. All 8 are one conv with a 2×2×2
    kernel (the taps a phase does not use are zero) on the input padded once at the far end,
    with 8·C_out output channels ordered (c_out, pd, ph, pw); three one-axis transposes,
    coarsest first, interleave the phases. BatchNorm is folded into the conv.

    Why one conv rather than 8: one padding instead of eight, and 64 output rows that fill
    tract's 16-row matrix kernel instead of eight products of 8 rows that half-fill it, for
    2.4× the multiply-adds; up1 at 640x480 136–150 → 104–111 ms in tract (models/README.md)."""

    def __init__(self, up: nn.Sequential):
        super().__init__()
        deconv, bn = up[0], up[1]
        assert deconv.kernel_size == (3, 3, 3) and deconv.stride == (2, 2, 2)
        assert deconv.padding == (1, 1, 1) and deconv.output_padding == (1, 1, 1) and deconv.bias is None
        scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
        shift = bn.bias - bn.running_mean * scale
        w = deconv.weight.detach() * scale.detach()[None, :, None, None, None]  # [cin, cout, 3,3,3]
        cin, cout = w.shape[0], w.shape[1]
        taps = ([1], [2, 0])  # kernel index per input offset (0, 1), even then odd phase
        k = torch.zeros(cout, 2, 2, 2, cin, 2, 2, 2)  # [c_out, pd, ph, pw, c_in, kd, kh, kw]
        for pd in (0, 1):
            for ph in (0, 1):
                for pw in (0, 1):
                    sub = w[:, :, taps[pd]][:, :, :, taps[ph]][:, :, :, :, taps[pw]]  # [cin, cout, ...]
                    kd, kh, kw = sub.shape[2:]
                    k[:, pd, ph, pw, :, :kd, :kh, :kw] = sub.transpose(0, 1)
        self.cout = cout
        self.conv = nn.Conv3d(cin, 8 * cout, 2, bias=True)
        self.conv.weight.data = k.reshape(8 * cout, cin, 2, 2, 2).contiguous()
        self.conv.bias.data = shift.detach().repeat_interleave(8).contiguous()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, _, d, h, w = x.shape
        y = self.conv(F.pad(x, (0, 1, 0, 1, 0, 1)))  # odd phases read one voxel past the end
        y = y.reshape(b, self.cout, 2, 2, 2, d, h, w)
        y = y.permute(0, 1, 5, 2, 3, 4, 6, 7)  # [b, c, d, pd, ph, pw, h, w]
        y = y.permute(0, 1, 2, 3, 6, 4, 5, 7)  # [b, c, d, pd, h, ph, pw, w]
        y = y.permute(0, 1, 2, 3, 4, 5, 7, 6)  # [b, c, d, pd, h, ph, w, pw]
        return y.reshape(b, self.cout, 2 * d, 2 * h, 2 * w)


def lower_for_tract(agg: net.Aggregator) -> net.Aggregator:
    """A copy of ``agg`` with every upsampling deconv written as :class:`PhaseDeconv3d`."""
    low = copy.deepcopy(agg).eval()
    low.up1, low.up2 = PhaseDeconv3d(agg.up1), PhaseDeconv3d(agg.up2)
    return low


class AggregatorGraph(nn.Module):
    """volume (, filter) -> cost [1,1,L,h,w], deconvs lowered (:func:`lower_for_tract`)."""

    def __init__(self, agg: net.Aggregator, filtered: bool):
        super().__init__()
        self.agg, self.filtered = lower_for_tract(agg), filtered

    def forward(self, volume, filt=None):
        return self.agg.cost5d(volume, filt if self.filtered else None)


def sha256(path: str) -> str:
    """Hex SHA-256 of a file."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _export(module: nn.Module, args: tuple, path: str, inputs: list[str], outputs: list[str], axes: dict) -> None:
    torch.onnx.export(
        module.eval(),
        args,
        path,
        input_names=inputs,
        output_names=outputs,
        dynamic_axes=axes,
        opset_version=OPSET,
        do_constant_folding=True,
        dynamo=False,  # the TorchScript exporter folds BatchNorm into the convolutions
    )


def export(ckpt: str, out: str, name: str = "gwcnet-lite-dv", default_preset: str = "acvnet-sceneflow",
           default_renewal: bool = True, default_steps: int | None = None,
           default_integration: bool = True) -> dict:
    """Writes the bundle; returns {graph: max abs diff vs PyTorch in onnxruntime}.
    ``default_renewal=False`` makes the bundle's default the preset without volume renewal,
    ``default_integration=False`` without dense integration (the last step's disparity alone);
    ``default_steps`` the step ablation of the acvnet-sceneflow schedule (``dv --steps``)."""
    os.makedirs(out, exist_ok=True)
    m = Model(ckpt)
    H, W = 64, 128
    h, w = H // 4, W // 4
    left = torch.randn(1, 3, H, W)
    right = torch.randn(1, 3, H, W)
    img_axes = {0: "batch", 2: "H", 3: "W"}
    feat_axes = {2: "h", 3: "w"}
    vol_axes = {3: "h", 4: "w"}
    enc_out = ["gwc_left", "gwc_right", "cat_left", "cat_right"]
    _export(EncoderGraph(m.encoder), (left, right), f"{out}/encoder.onnx", ["left", "right"], enc_out,
            {"left": img_axes, "right": img_axes} | {k: feat_axes for k in enc_out})
    vol = torch.randn(1, net.VOLUME_CHANNELS, net.LEVELS, h, w)
    filt = torch.rand(1, 1, net.LEVELS, h, w)
    _export(AggregatorGraph(m.base, False), (vol,), f"{out}/base_aggregator.onnx", ["volume"], ["cost"],
            {"volume": vol_axes, "cost": vol_axes})
    _export(AggregatorGraph(m.dv, True), (vol, filt), f"{out}/aggregator.onnx", ["volume", "filter"], ["cost"],
            {"volume": vol_axes, "filter": vol_axes, "cost": vol_axes})
    m.bias.numpy().astype("<f4").tofile(f"{out}/time_bias.bin")
    files = ["encoder.onnx", "base_aggregator.onnx", "aggregator.onnx", "time_bias.bin"]
    sums = {f: sha256(f"{out}/{f}") for f in files}
    default_lines = ""
    if default_steps is not None:
        default_lines += f"# The default is the step ablation of its schedule (chosen on validation data).\ndefault_steps = {default_steps}\n"
    if not default_renewal:
        default_lines += "# The default runs without volume renewal (chosen on validation data).\ndefault_renewal = false\n"
    if not default_integration:
        default_lines += ("# The default outputs the last step alone, without dense integration (chosen on validation data)."
                          "\ndefault_integration = false\n")
    toml = f'''# DiffuVolume model bundle (DESIGN §4). Generated by `python -m models.export`.
format = 1
name = "{name}"
maxdisp = {net.MAXDISP}
downsample = 4
levels = {net.LEVELS}
channels = {net.VOLUME_CHANNELS}
timesteps = {net.T_STEPS}
pad_multiple = {net.PAD_MULTIPLE}
default_preset = "{default_preset}"
{default_lines}trained_iterations = {m.iters}

[normalisation]
# RGB order; pixel / 255, then (x - mean) / std.
mean = [{", ".join(str(v) for v in net.MEAN)}]
std = [{", ".join(str(v) for v in net.STD)}]

[volume]
form = "features"
# C = groups + 2 * cat_features: group-wise correlation means, left cat features, right cat features at x - l.
recipe = "gwc+concat"
groups = {net.GROUPS}
gwc_features = {net.GWC_FEATURES}
cat_features = {net.CAT_FEATURES}

[graphs.encoder]
file = "encoder.onnx"
inputs = ["left", "right"]
outputs = ["gwc_left", "gwc_right", "cat_left", "cat_right"]

[graphs.base_aggregator]
file = "base_aggregator.onnx"
inputs = ["volume"]
outputs = ["cost"]

[graphs.aggregator]
file = "aggregator.onnx"
inputs = ["volume", "filter"]
outputs = ["cost"]

[time_bias]
file = "time_bias.bin"
dtype = "f32le"
shape = [{net.T_STEPS}, {net.LEVELS}]

[sha256]
''' + "".join(f'"{f}" = "{s}"\n' for f, s in sums.items())
    with open(f"{out}/model.toml", "w") as f:
        f.write(toml)
    return check(out, m, left, right, vol, filt)


def check(out: str, m: Model, left, right, vol, filt) -> dict:
    """Max abs difference of each graph in onnxruntime against PyTorch."""
    import onnxruntime as ort

    def run(name, feeds):
        s = ort.InferenceSession(f"{out}/{name}", providers=["CPUExecutionProvider"])
        return s.run(None, {k: v.numpy() for k, v in feeds.items()})

    diffs = {}
    with torch.no_grad():
        ref = m.encoder(left, right)
        got = run("encoder.onnx", {"left": left, "right": right})
        diffs["encoder"] = max(float(np.abs(g - r.numpy()).max()) for g, r in zip(got, ref))
        diffs["base_aggregator"] = float(np.abs(run("base_aggregator.onnx", {"volume": vol})[0] - m.base.cost5d(vol).numpy()).max())
        diffs["aggregator"] = float(np.abs(run("aggregator.onnx", {"volume": vol, "filter": filt})[0] - m.dv.cost5d(vol, filt).numpy()).max())
    return diffs


def main() -> None:
    """Command line (see module docs)."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--ckpt", default="models/runs/ref/dv.pt")
    p.add_argument("--out", default="models/bundle")
    p.add_argument("--preset", default="acvnet-sceneflow", help="the bundle's default sampler preset")
    p.add_argument("--no-renewal", action="store_true", help="the default runs the preset without volume renewal")
    p.add_argument("--no-integration", action="store_true",
                   help="the default outputs the last step's disparity alone, without dense integration")
    p.add_argument("--steps", type=int, help="the default is this many steps of the acvnet-sceneflow schedule")
    a = p.parse_args()
    diffs = export(a.ckpt, a.out, default_preset=a.preset, default_renewal=not a.no_renewal, default_steps=a.steps,
                   default_integration=not a.no_integration)
    for k, v in diffs.items():
        print(f"onnxruntime vs PyTorch, {k}: max abs diff {v:.3g}")


if __name__ == "__main__":
    main()
