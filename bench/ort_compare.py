"""tract (through `dv bench`) vs onnxruntime on the same graphs and shapes, in one run.

    python bench/ort_compare.py --dv target/release/dv --size 640x480 --threads 1,2 --runs 3

For each thread count: `dv bench --json` gives tract's median time of the encoder, the base
aggregator and one DiffuVolume aggregator pass; this script then runs the bundle's same ONNX
files in onnxruntime (CPU provider, the same thread count for intra-op, sequential execution)
on inputs of the same shapes, median of the same number of runs after one warm-up, and prints
the ratio tract / onnxruntime per graph. The machine's CPU and core count are printed first.

On a shared host the ratio moves with the other tenants' load: ``--repeat N`` alternates the
two sides N times (one row per graph, thread count and round), and ``--busy K`` keeps K
busy-looping processes running throughout, the load of other work on a board, so both sides
are measured under the same contention.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import time

import numpy as np
import onnxruntime as ort

GRAPHS = [("encoder", "encoder.onnx", "encoder_ms"), ("base", "base_aggregator.onnx", "base_ms"), ("pass", "aggregator.onnx", "pass_ms")]


def cpu_name() -> str:
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def feeds(name: str, w: int, h: int, channels: int, levels: int, rng: np.random.Generator) -> dict:
    if name == "encoder.onnx":
        x = lambda: rng.standard_normal((1, 3, h, w), dtype=np.float32)
        return {"left": x(), "right": x()}
    vol = rng.standard_normal((1, channels, levels, h // 4, w // 4), dtype=np.float32)
    if name == "base_aggregator.onnx":
        return {"volume": vol}
    filt = rng.random((1, 1, levels, h // 4, w // 4), dtype=np.float32)
    return {"volume": vol, "filter": filt / filt.sum(axis=2, keepdims=True)}


def ort_ms(path: str, feed: dict, threads: int, runs: int) -> float:
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    s = ort.InferenceSession(path, so, providers=["CPUExecutionProvider"])
    s.run(None, feed)  # warm-up
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        s.run(None, feed)
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times)


def measure(a: argparse.Namespace, t: int, round_: int, padded: tuple[int, int], dims: tuple[int, int]) -> list[dict]:
    """One round on `t` threads: `dv bench` (tract), then each graph in onnxruntime."""
    (pw, ph), (channels, levels) = padded, dims
    cmd = [a.dv, "bench", "--size", a.size, "--runs", str(a.runs), "--precisions", "f32", "--thread-counts", str(t), "--model", a.bundle, "--retain", str(a.retain), "--json"]
    out = subprocess.run(cmd, capture_output=True, text=True)
    if out.returncode != 0:
        sys.exit(f"dv bench failed: {out.stderr.strip()}")
    tract = json.loads(out.stdout)["results"][0]
    rng = np.random.default_rng(0)
    rows = []
    for label, file, key in GRAPHS:
        o = ort_ms(os.path.join(a.bundle, file), feeds(file, pw, ph, channels, levels, rng), t, a.runs)
        r = tract[key] / o
        rows.append({"graph": label, "threads": t, "round": round_, "tract_ms": tract[key], "ort_ms": o, "ratio": r})
        print(f"{label:<8} {t:>3} {round_:>5} {tract[key]:>10.1f} {o:>10.1f} {r:>10.2f}", flush=True)
    return rows


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dv", default="target/release/dv", help="the dv binary")
    p.add_argument("--bundle", default="models/bundle")
    p.add_argument("--size", default="640x480")
    p.add_argument("--threads", default="1,2")
    p.add_argument("--runs", type=int, default=3)
    p.add_argument("--repeat", type=int, default=1, help="rounds of every thread count, alternating the two sides")
    p.add_argument("--busy", type=int, default=0, help="busy-looping processes kept running while measuring")
    p.add_argument("--json", help="also write the rows here")
    p.add_argument("--retain", default="auto", help="dv's --retain budget for the tract side: MB or auto (its default)")
    a = p.parse_args()
    w, h = (int(v) for v in a.size.lower().split("x"))
    pw, ph = -(-w // 16) * 16, -(-h // 16) * 16  # the pad multiple of the shipped bundle
    print(f"machine: {cpu_name()}, {os.cpu_count()} logical cores; onnxruntime {ort.__version__}; size {w}x{h} (padded {pw}x{ph})")
    import tomllib

    manifest = tomllib.load(open(os.path.join(a.bundle, "model.toml"), "rb"))
    channels, levels = manifest["channels"], manifest["levels"]
    rows = []
    print(f"{'graph':<8} {'thr':>3} {'round':>5} {'tract ms':>10} {'ort ms':>10} {'tract/ort':>10}")
    thread_counts = [int(v) for v in a.threads.split(",")]
    busy = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(a.busy)]
    try:
        for round_ in range(1, a.repeat + 1):
            for t in thread_counts:
                rows += measure(a, t, round_, (pw, ph), (channels, levels))
    finally:
        for b in busy:
            b.kill()
            b.wait()
    if a.json:
        json.dump({"cpu": cpu_name(), "cores": os.cpu_count(), "size": a.size, "busy": a.busy, "rows": rows}, open(a.json, "w"), indent=1)


if __name__ == "__main__":
    main()
