"""int8 variants of a bundle's graphs: static QOperator quantisation of the convolutions only
(``QLinearConv``; no ``QLinearAdd``, which tract does not run), per-channel weights,
calibrated on validation scenes.

By default only the two aggregators are quantised (~90 % of a default frame's multiply-adds);
the encoder stays f32 and ``dv-tract`` runs its f32 graph in int8 mode. As int8, the retrained
encoder alone moved the base network's disparity by 1.30 px mean on four held-out val scenes
at 320×128 (onnxruntime), 0.75 px with its image convs in float, where both
aggregators together cost 0.33 px (`bench/precision.py --preset base`). ``--graphs`` chooses.

Kept in float inside a quantised graph: a convolution with one output channel that makes a
graph output (the aggregators' head: as int8 it is a one-row matrix product on tract's 8-row
kernels behind an im2col of 27·C rows, 37 % of an int8 pass at 320×240, dv-tract/README.md;
in float ``dv-tract`` runs it in ``dv-core`` as it does for f32), and the convolutions that
read the images (three input channels; the first layer loses the most).

Writes ``*.int8.onnx`` next to the float graphs, removes those of graphs not chosen, and
reports each graph's output error against the float graph in onnxruntime.

    python -m models.quantize --bundle models/bundle --ckpt models/runs/ref/dv.pt
"""

from __future__ import annotations

import argparse
import os

import numpy as np
import torch

from . import net, synth
from .export import sha256
from .pipeline import Model


class _Reader:
    """onnxruntime calibration reader over a list of feed dicts."""

    def __init__(self, feeds: list[dict]):
        self.it = iter(feeds)

    def get_next(self):
        return next(self.it, None)


def calibration(m: Model, count: int, height: int, width: int) -> dict[str, list[dict]]:
    """Feeds for each graph from ``count`` validation scenes."""
    feeds: dict[str, list[dict]] = {"encoder": [], "base_aggregator": [], "aggregator": []}
    lo = synth.SPLITS["val"][0]
    gen = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for i in range(count):
            s = synth.render(lo + i, height, width)
            lt = net.normalise(torch.from_numpy(s.left)[None])
            rt = net.normalise(torch.from_numpy(s.right)[None])
            feeds["encoder"].append({"left": lt.numpy(), "right": rt.numpy()})
            vol = net.build_volume(*m.encoder(lt, rt))
            feeds["base_aggregator"].append({"volume": vol.numpy()})
            filt = torch.rand(1, 1, *vol.shape[2:], generator=gen)
            feeds["aggregator"].append({"volume": vol.numpy(), "filter": filt.numpy()})
    return feeds


def float_convs(path: str) -> list[str]:
    """Names of the convolutions kept in float: those with one output channel whose output is
    a graph output (the heads), and those that read an image input (three channels)."""
    import onnx

    g = onnx.load(path).graph
    dims = {t.name: list(t.dims) for t in g.initializer if t.dims}
    outputs = {o.name for o in g.output}
    images = {i.name for i in g.input if len(i.type.tensor_type.shape.dim) == 4
              and i.type.tensor_type.shape.dim[1].dim_value == 3}
    keep = []
    for n in g.node:
        if n.op_type != "Conv":
            continue
        w = dims.get(n.input[1], [])
        head = n.output[0] in outputs and w[:1] == [1]
        if head or n.input[0] in images:
            keep.append(n.name)
    return keep


def main() -> None:
    """Command line (see module docs)."""
    import onnxruntime as ort
    from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_static
    from onnxruntime.quantization.shape_inference import quant_pre_process

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--bundle", default="models/bundle")
    p.add_argument("--ckpt", default="models/runs/ref/dv.pt")
    p.add_argument("--count", type=int, default=8)
    p.add_argument("--calibrate", choices=["minmax", "percentile", "entropy"], default="minmax",
                   help="how activation ranges are calibrated (onnxruntime's CalibrationMethod)")
    p.add_argument("--graphs", default="base_aggregator,aggregator",
                   help="comma-separated graphs to quantise (encoder, base_aggregator, aggregator); "
                   "the others' int8 files are removed from the bundle")
    a = p.parse_args()
    chosen = a.graphs.split(",")
    known = ("encoder", "base_aggregator", "aggregator")
    if not chosen or any(g not in known for g in chosen):
        p.error(f"--graphs: choose from {', '.join(known)}")
    method = {"minmax": CalibrationMethod.MinMax, "percentile": CalibrationMethod.Percentile,
              "entropy": CalibrationMethod.Entropy}[a.calibrate]
    m = Model(a.ckpt)
    feeds = calibration(m, a.count, 64, 160)
    digests = {}
    for name in known:
        stale = f"{a.bundle}/{name}.int8.onnx"
        if name not in chosen and os.path.exists(stale):
            os.remove(stale)
            print(f"{name}: removed {stale} (not in --graphs)")
    for name, fs in feeds.items():
        if name not in chosen:
            continue
        src, dst = f"{a.bundle}/{name}.onnx", f"{a.bundle}/{name}.int8.onnx"
        # Fold the exporter's Identity-wrapped weights into initializers first.
        pre = f"{a.bundle}/{name}.pre.onnx"
        quant_pre_process(src, pre, skip_symbolic_shape=True)
        quantize_static(pre, dst, _Reader(fs[:-1]), quant_format=QuantFormat.QOperator, op_types_to_quantize=["Conv"],
                        per_channel=True, activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
                        calibrate_method=method, nodes_to_exclude=float_convs(pre))
        ref = ort.InferenceSession(src, providers=["CPUExecutionProvider"]).run(None, fs[-1])
        got = ort.InferenceSession(dst, providers=["CPUExecutionProvider"]).run(None, fs[-1])
        os.remove(pre)
        err = max(float(np.abs(g - r).max() / (np.ptp(r) + 1e-12)) for g, r in zip(got, ref))
        print(f"{name}: int8 vs f32 max abs diff / range = {err:.3g} (held-out calibration scene)")
        digests[f"{name}.int8.onnx"] = sha256(dst)
    # `[sha256]` is the manifest's last table: the int8 files' digests join it.
    with open(f"{a.bundle}/model.toml") as f:
        lines = [ln for ln in f if not any(ln.startswith(f'"{k}.int8.onnx"') for k in known)]
    with open(f"{a.bundle}/model.toml", "w") as f:
        f.writelines(lines + [f'"{k}" = "{v}"\n' for k, v in digests.items()])


if __name__ == "__main__":
    main()
