"""CI smoke test of the whole recipe at a tiny size: check the pinned test split, generate a few scenes, train the base and
the DV stage for 2 iterations each (the DV stage on the base's own answers), export, and
check every exported graph against PyTorch in onnxruntime (max abs diff printed; fails
above 1e-3), then write the int8 variants (``models.quantize``: the aggregators', none for the
encoder, their checksums in ``model.toml``).

    python -m models.smoke --out /tmp/dv-smoke
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys

from . import export, synth


def main() -> None:
    """Command line (see module docs)."""
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--out", default="/tmp/dv-smoke")
    a = p.parse_args()
    shutil.rmtree(a.out, ignore_errors=True)
    os.makedirs(a.out)
    synth.check_split("test", 2)  # the pinned test split still renders as committed
    synth.write_split("test", 3, f"{a.out}/data", 64, 128)
    assert len(os.listdir(f"{a.out}/data")) == 3
    common = ["--out", f"{a.out}/run", "--iters", "2", "--height", "64", "--width", "128", "--pool", "4", "--batch", "2", "--log-every", "1", "--val-count", "2", "--val-every", "1"]
    for stage in ("base", "dv"):
        # The DV stage noises the base's own answer in every batch (`--base-filter`'s path).
        extra = ["--base-filter", "1"] if stage == "dv" else []
        subprocess.run([sys.executable, "-m", "models.train", "--stage", stage, *common, *extra], check=True)
    diffs = export.export(f"{a.out}/run/dv.pt", f"{a.out}/bundle")
    for k, v in diffs.items():
        print(f"onnxruntime vs PyTorch, {k}: max abs diff {v:.3g}")
    bad = {k: v for k, v in diffs.items() if not v < 1e-3}
    if bad:
        sys.exit(f"exported graphs disagree with PyTorch: {bad}")
    subprocess.run([sys.executable, "-m", "models.quantize", "--bundle", f"{a.out}/bundle",
                    "--ckpt", f"{a.out}/run/dv.pt", "--count", "2"], check=True)
    toml = open(f"{a.out}/bundle/model.toml").read()
    for name in ("base_aggregator", "aggregator"):
        if not os.path.isfile(f"{a.out}/bundle/{name}.int8.onnx") or f'"{name}.int8.onnx"' not in toml:
            sys.exit(f"models.quantize wrote no {name}.int8.onnx or no checksum for it")
    if os.path.exists(f"{a.out}/bundle/encoder.int8.onnx") or "encoder.int8.onnx" in toml:
        sys.exit("models.quantize wrote an int8 encoder by default")
    print("smoke test passed")


if __name__ == "__main__":
    main()
