"""Which of the encoder's convolutions costs int8 its accuracy.

    python -m models.int8_probe --bundle models/bundle --ckpt models/checkpoints/ref-dv.pt

Quantises ``encoder.onnx`` as ``models.quantize`` does (QLinearConv, per-channel weights,
calibrated on the first validation scenes), once with every convolution in int8 and once with
each layer (left and right copies together) kept in float, then some combinations. For each it
prints, on held-out validation scenes at the training size: the four feature maps' mean
|int8 − f32| over their standard deviation, and the mean |Δ| of the base network's disparity
(PyTorch, f32) built from the int8 features. Writes nothing but temporary files.
"""

from __future__ import annotations

import argparse
import os
import tempfile

import numpy as np
import torch

from . import net, synth
from .pipeline import Model
from .quantize import _Reader, calibration


def main() -> None:
    """Command line (see module docs)."""
    import onnx
    import onnxruntime as ort
    from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_static
    from onnxruntime.quantization.shape_inference import quant_pre_process

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--bundle", default="models/bundle")
    p.add_argument("--ckpt", default="models/checkpoints/ref-dv.pt")
    p.add_argument("--count", type=int, default=8, help="calibration scenes (the last is held out)")
    p.add_argument("--calib-size", default="64x160", help="HxW of the calibration scenes")
    p.add_argument("--calibrate", choices=["minmax", "percentile"], default="minmax")
    p.add_argument("--test", type=int, default=4, help="held-out val scenes (from the 21st)")
    p.add_argument("--size", default="128x320", help="HxW of the held-out scenes (training size)")
    a = p.parse_args()
    torch.set_num_threads(1)
    method = {"minmax": CalibrationMethod.MinMax, "percentile": CalibrationMethod.Percentile}[a.calibrate]
    m = Model(a.ckpt)
    ch, cw = (int(v) for v in a.calib_size.split("x"))
    th, tw = (int(v) for v in a.size.split("x"))
    feeds = calibration(m, a.count, ch, cw)["encoder"]
    tmp = tempfile.mkdtemp()
    pre, dst = os.path.join(tmp, "encoder.pre.onnx"), os.path.join(tmp, "encoder.int8.onnx")
    quant_pre_process(os.path.join(a.bundle, "encoder.onnx"), pre, skip_symbolic_shape=True)
    layers: dict[str, list[str]] = {}
    for n in onnx.load(pre).graph.node:
        if n.op_type == "Conv":  # the right view's copy is the same name with `_1`
            layers.setdefault(n.name.replace("_1/", "/"), []).append(n.name)

    lo = synth.SPLITS["val"][0]
    test = []
    for i in range(20, 20 + a.test):
        s = synth.render(lo + i, th, tw)
        test.append({"left": net.normalise(torch.from_numpy(s.left)[None]).numpy(),
                     "right": net.normalise(torch.from_numpy(s.right)[None]).numpy()})

    def disparity(outs):
        with torch.no_grad():
            return net.regress(m.base(net.build_volume(*[torch.from_numpy(o) for o in outs])))[0].numpy()

    f32 = ort.InferenceSession(os.path.join(a.bundle, "encoder.onnx"), providers=["CPUExecutionProvider"])
    refs = [f32.run(None, f) for f in test]
    ref_d = [disparity(r) for r in refs]

    def row(label: str, keep: list[str]) -> None:
        quantize_static(pre, dst, _Reader(feeds[:-1]), quant_format=QuantFormat.QOperator, op_types_to_quantize=["Conv"],
                        per_channel=True, activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
                        calibrate_method=method, nodes_to_exclude=keep)
        q = ort.InferenceSession(dst, providers=["CPUExecutionProvider"])
        feat, disp = [], []
        for f, r, rd in zip(test, refs, ref_d):
            g = q.run(None, f)
            feat.append(np.mean([np.abs(x - y).mean() / y.std() for x, y in zip(g, r)]))
            disp.append(np.abs(disparity(g) - rd).mean())
        print(f"{label:44s} features {np.mean(feat):.4f}  base disparity {np.mean(disp):.3f} px", flush=True)

    row("every conv int8", [])
    for name, nodes in layers.items():
        row(f"in float: {name}", nodes)
    def kept(*parts: str) -> list[str]:
        return [c for name, nodes in layers.items() if any(p in name for p in parts) for c in nodes]

    row("in float: stem.0 and stem.1", kept("stem.0", "stem.1"))
    row("in float: stem.0, res.0/b, res.1/a", kept("stem.0", "res.0/b", "res.1/a"))

if __name__ == "__main__":
    main()
